// Height map sampling and bump normals, shared by the bump fragment shader and the displacement shaders.
uniform sampler2D u_height_map;  // red channel in [0, 1]
uniform float u_height_scale;    // scene units of displacement per unit of height
uniform float u_normal_scale;    // extra multiplier on the slope of the bumps

float height_at(vec2 uv) {
    return textureLod(u_height_map, uv, 0.0).r;
}

// Normal of the surface moved by height * u_height_scale along its normal. The height map's slope is taken in
// tangent space (per scene unit along T and B, hence the division by |dP/du| and |dP/dv|) and brought to world
// space through the TBN matrix, so bump and displacement shade alike.
vec3 bumped_normal(vec3 n, vec3 dp_du, vec3 dp_dv, vec2 uv) {
    vec2 texel = 1.0 / vec2(textureSize(u_height_map, 0));
    float dh_du = (height_at(uv + vec2(texel.x, 0.0)) - height_at(uv - vec2(texel.x, 0.0))) / (2.0 * texel.x);
    float dh_dv = (height_at(uv + vec2(0.0, texel.y)) - height_at(uv - vec2(0.0, texel.y))) / (2.0 * texel.y);
    vec3 t = normalize(dp_du - dot(dp_du, n) * n);
    vec3 b = cross(n, t);
    // Keep B pointing along +v whatever the handedness of the mesh's parametrisation.
    if (dot(b, dp_dv) < 0.0) {
        b = -b;
    }
    mat3 tbn = mat3(t, b, n);
    float k = u_height_scale * u_normal_scale;
    vec3 n_tangent = vec3(-k * dh_du / max(length(dp_du), 1e-6), -k * dh_dv / max(length(dp_dv), 1e-6), 1.0);
    return normalize(tbn * n_tangent);
}

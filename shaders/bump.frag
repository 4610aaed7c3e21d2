#version 330
#include "surface.glsl"
#include "lighting.glsl"
#include "heightmap.glsl"

// Used by both bump and displacement: only the shading normal changes here, the geometry is the vertex shader's.
void main() {
    // Perturb the mesh's own normal, then turn it to the eye: bumps seen from the back of the cloth are dents.
    vec3 normal = bumped_normal(normalize(v_normal), v_tangent, v_bitangent, v_uv);
    normal = gl_FrontFacing ? normal : -normal;
    out_color = vec4(blinn_phong(v_position, normal, u_color), 1.0);
}

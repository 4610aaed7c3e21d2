#version 330
#include "heightmap.glsl"

uniform mat4 u_view_projection;

in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_tangent;
in vec3 in_bitangent;

out vec3 v_position;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_tangent;
out vec3 v_bitangent;

void main() {
    // As CS184: vertices move along the normal by h(u, v) * k_h, so the silhouette follows the height map only as
    // finely as the mesh is tessellated.
    vec3 n = normalize(in_normal);
    v_position = in_position + n * height_at(in_uv) * u_height_scale;
    v_normal = in_normal;
    v_uv = in_uv;
    v_tangent = in_tangent;
    v_bitangent = in_bitangent;
    gl_Position = u_view_projection * vec4(v_position, 1.0);
}

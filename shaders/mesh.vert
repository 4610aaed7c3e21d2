#version 330

uniform mat4 u_view_projection;

in vec3 in_position;   // world position, scene units
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_tangent;    // dP/du
in vec3 in_bitangent;  // dP/dv

out vec3 v_position;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_tangent;
out vec3 v_bitangent;

void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_uv = in_uv;
    v_tangent = in_tangent;
    v_bitangent = in_bitangent;
    gl_Position = u_view_projection * vec4(in_position, 1.0);
}

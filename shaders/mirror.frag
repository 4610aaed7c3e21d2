#version 330
#include "surface.glsl"

uniform vec3 u_cam_pos;
uniform samplerCube u_environment;

void main() {
    vec3 w_o = normalize(u_cam_pos - v_position);
    vec3 w_i = reflect(-w_o, facing_normal());
    out_color = vec4(texture(u_environment, w_i).rgb, 1.0);
}

#version 330
#include "surface.glsl"

uniform vec3 u_cam_pos;
uniform vec3 u_light_pos;
uniform float u_p;

// Cel shading: flat bands instead of a continuous falloff, so the light's distance plays no part.
const vec3 SHADOW_TINT = vec3(0.55, 0.65, 1.0);  // cool blue in the shade, as in painted cels
const vec3 MID_TINT = vec3(0.85, 0.9, 1.0);
const float RIM_WIDTH = 0.25;                    // of n . v below which the outline darkens

void main() {
    vec3 n = facing_normal();
    vec3 l = normalize(u_light_pos - v_position);
    vec3 v = normalize(u_cam_pos - v_position);
    vec3 h = normalize(l + v);
    float n_dot_l = dot(n, l);
    vec3 color;
    if (n_dot_l > 0.6) {
        color = u_color;
    } else if (n_dot_l > 0.2) {
        color = 0.65 * u_color * MID_TINT;
    } else {
        color = 0.35 * u_color * SHADOW_TINT;
    }
    // A hard dot where Blinn-Phong's highlight would be brightest; a quarter of the exponent makes it visible.
    if (n_dot_l > 0.0 && pow(max(dot(n, h), 0.0), u_p * 0.25) > 0.5) {
        color = vec3(1.0);
    }
    if (dot(n, v) < RIM_WIDTH) {
        color *= 0.4;
    }
    out_color = vec4(color, 1.0);
}

#version 330
#include "surface.glsl"

uniform vec3 u_cam_pos;
uniform vec3 u_light_pos;
uniform float u_p;
uniform float u_outline;  // 1 to darken the rim; 0 for flat objects, whose whole surface is at a grazing angle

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
    // Lit band below full white so the specular dot stands out on a white cloth.
    if (n_dot_l > 0.75) {
        color = 0.9 * u_color;
    } else if (n_dot_l > 0.35) {
        color = 0.62 * u_color * MID_TINT;
    } else {
        color = 0.35 * u_color * SHADOW_TINT;
    }
    // A hard dot where Blinn-Phong's highlight would be brightest; a quarter of the exponent makes it visible.
    if (n_dot_l > 0.0 && pow(max(dot(n, h), 0.0), u_p * 0.25) > 0.5) {
        color = vec3(1.0);
    }
    if (u_outline > 0.5 && dot(n, v) < RIM_WIDTH) {
        color *= 0.4;
    }
    out_color = vec4(color, 1.0);
}

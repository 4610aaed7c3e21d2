#version 330
#include "surface.glsl"
#include "lighting.glsl"

void main() {
    out_color = vec4(blinn_phong(v_position, facing_normal(), u_color), 1.0);
}

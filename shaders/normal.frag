#version 330
#include "surface.glsl"

void main() {
    out_color = vec4(facing_normal() * 0.5 + 0.5, 1.0);
}

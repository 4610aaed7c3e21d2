#version 330
#include "surface.glsl"

uniform sampler2D u_texture;

// Unlit, as CS184's texture shader: the image itself is what is being checked.
void main() {
    out_color = vec4(texture(u_texture, v_uv).rgb, 1.0);
}

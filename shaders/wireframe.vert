#version 330

// One spring as a screen-space quad of a fixed width in pixels, drawn as an instanced triangle strip: core-profile
// OpenGL has no wide lines, and a quad's width does not depend on how a driver rasterises lines.

uniform mat4 u_view_projection;
uniform vec2 u_viewport;      // framebuffer width and height, pixels
uniform float u_width;        // width of the quad, pixels
uniform float u_depth_offset; // added to the normalised device depth; negative draws in front of equal depths

in vec2 in_corner;  // per vertex: (0 at the start, 1 at the end; -1 or +1 across the spring)
in vec3 in_start;   // per spring: end points, world, scene units
in vec3 in_end;

void main() {
    vec4 a = u_view_projection * vec4(in_start, 1.0);
    vec4 b = u_view_projection * vec4(in_end, 1.0);
    // Cut the spring at the near plane (z = -w), so both ends have a defined position on screen.
    float da = a.z + a.w;
    float db = b.z + b.w;
    if (da < 0.0 && db < 0.0) {
        gl_Position = vec4(0.0, 0.0, -2.0, 1.0);  // wholly behind the eye: outside the clip volume
        return;
    }
    if (da < 0.0) a = mix(a, b, da / (da - db));
    if (db < 0.0) b = mix(b, a, db / (db - da));

    vec2 screen_a = a.xy / a.w * u_viewport;  // twice the pixel position; only directions are used
    vec2 screen_b = b.xy / b.w * u_viewport;
    vec2 along = screen_b - screen_a;
    // A spring seen end-on has no direction on screen; any will do for its square dot.
    vec2 across = length(along) > 1e-6 ? normalize(vec2(-along.y, along.x)) : vec2(0.0, 1.0);

    vec4 p = mix(a, b, in_corner.x);
    // Half the width each side, in normalised device units (2 per viewport), scaled back to clip space by w.
    vec2 offset = across * in_corner.y * u_width / u_viewport;
    gl_Position = vec4(p.xy + offset * p.w, p.z + u_depth_offset * p.w, p.w);
}

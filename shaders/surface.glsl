// Inputs every surface fragment shader receives from mesh.vert or displacement.vert.
in vec3 v_position;   // world position, scene units
in vec3 v_normal;     // world normal, not normalised after interpolation
in vec2 v_uv;
in vec3 v_tangent;    // dP/du, scene units per unit of u
in vec3 v_bitangent;  // dP/dv, scene units per unit of v

uniform vec3 u_color;  // albedo of the object being drawn

out vec4 out_color;

// The cloth is a single sheet seen from both sides: shade the side that faces the eye.
vec3 facing_normal() {
    vec3 n = normalize(v_normal);
    return gl_FrontFacing ? n : -n;
}

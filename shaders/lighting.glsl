// Blinn-Phong lighting shared by the phong, bump and displacement materials (CS184 Part 5 constants by default).
uniform vec3 u_cam_pos;          // world position of the eye, scene units
uniform vec3 u_light_pos;        // world position of the point light, scene units
uniform vec3 u_light_intensity;  // radiant intensity; irradiance falls off as 1 / r^2
uniform vec3 u_ambient;          // ambient light colour
uniform float u_ka;
uniform float u_kd;
uniform float u_ks;
uniform float u_p;               // Blinn-Phong exponent
uniform vec3 u_terms;            // 1 or 0 for the ambient, diffuse and specular terms, to show each term alone

vec3 blinn_phong(vec3 position, vec3 normal, vec3 albedo) {
    vec3 to_light = u_light_pos - position;
    float r2 = dot(to_light, to_light);
    vec3 l = to_light * inversesqrt(r2);
    vec3 v = normalize(u_cam_pos - position);
    vec3 h = normalize(l + v);
    vec3 irradiance = u_light_intensity / r2;
    float n_dot_l = dot(normal, l);
    vec3 ambient = u_ka * u_ambient * albedo;
    vec3 diffuse = u_kd * albedo * irradiance * max(n_dot_l, 0.0);
    // No highlight on a face turned away from the light: the half vector can still align with the normal there.
    vec3 specular = n_dot_l > 0.0 ? u_ks * irradiance * pow(max(dot(normal, h), 0.0), u_p) : vec3(0.0);
    return u_terms.x * ambient + u_terms.y * diffuse + u_terms.z * specular;
}

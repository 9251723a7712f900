// Behrens-Ratering pass 2: a view-aligned slice, back to front, lit by the reconstructed shadow volume.
in vec3 v_world;
uniform vec3 u_eye;
uniform vec3 u_normal;            // = v, the view axis
uniform float u_spacing;          // d
uniform bool u_has_sun;
uniform sampler3D u_shadow_volume;  // layer k: sun transmittance at light plane s0 + k d_light
uniform vec3 u_light_u;
uniform vec3 u_light_v;
uniform vec2 u_light_lo;
uniform vec2 u_light_size;
uniform vec3 u_light_dir;         // d_l
uniform float u_light_s0;
uniform float u_light_spacing;
uniform float u_light_layers;     // light slices + 1
out vec4 out_color;

#if FLOOR
void main() {  // the same fetches and the same blending, none of the arithmetic
    vec2 uv = (vec2(dot(v_world, u_light_u), dot(v_world, u_light_v)) - u_light_lo) / u_light_size;
    float layer = (dot(v_world, u_light_dir) - u_light_s0) / u_light_spacing;
    float t = FETCH3D(u_volume, (v_world - u_box_min) / u_box_size).r;
    if (u_has_sun) t += FETCH3D(u_shadow_volume, vec3(uv, (layer + 0.5) / u_light_layers)).r;
    t += diffusion_fetch(v_world);
    out_color = vec4(vec3(1e-3 * t), 1.0 - 1e-3 * t);
}
#else
void main() {
    vec3 w = normalize(v_world - u_eye);
    float dt = u_spacing / max(abs(dot(w, u_normal)), 1e-6);
    float sigma = sigma_t(v_world);
    if (!u_has_sun) {
        out_color = vec4(0.0, 0.0, 0.0, attenuation(sigma * dt));
        return;
    }
    vec2 uv = (vec2(dot(v_world, u_light_u), dot(v_world, u_light_v)) - u_light_lo) / u_light_size;
    float layer = (dot(v_world, u_light_dir) - u_light_s0) / u_light_spacing;  // 0 .. light slices
    vec4 t_sun = FETCH3D(u_shadow_volume, vec3(uv, (layer + 0.5) / u_light_layers));  // octave channels
    // t_sun is the sun's transmittance at the sample itself, so the exact rule needs no half-interval shift
    out_color = slice_terms(sigma, dt, 0.0, t_sun, dot(w, u_sun), true);
    out_color.rgb += diffusion_term(v_world, -w, sigma, dt, out_color.a);
}
#endif

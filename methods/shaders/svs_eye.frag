// SVS eye pass: one shadow-view slice seen from the eye, lit by the shadow buffer that holds the sun's
// transmittance accumulated over the slices already processed.
in vec3 v_world;
uniform vec3 u_eye;
uniform vec3 u_normal;            // slice normal n
uniform float u_spacing;          // d
uniform float u_light_interval;   // d / cos(theta_s)
uniform float u_const_interval;   // d / cos(theta_e): the naive eye interval, exact only on the view axis
uniform bool u_back_to_front;
uniform bool u_has_sun;
uniform sampler2D u_shadow;
#if SPREAD
uniform sampler2D u_spread_light;  // the channels that spread (1-3), coarser; u_shadow keeps channel 0
#endif
uniform vec3 u_light_u;
uniform vec3 u_light_v;
uniform vec2 u_light_lo;
uniform vec2 u_light_size;
out vec4 out_color;

#if FLOOR
void main() {  // the same fetches and the same blending, none of the arithmetic
    vec2 uv = (vec2(dot(v_world, u_light_u), dot(v_world, u_light_v)) - u_light_lo) / u_light_size;
    float t = FETCH3D(u_volume, (v_world - u_box_min) / u_box_size).r;
    if (u_has_sun) t += FETCH2D(u_shadow, uv).r;
#if SPREAD
    t += FETCH2D(u_spread_light, uv).g;
#endif
    t += diffusion_fetch(v_world);
    out_color = vec4(vec3(1e-3 * t), 1.0 - 1e-3 * t);
}
#else
void main() {
    vec3 w = normalize(v_world - u_eye);
#if EYE_INTERVAL == 1
    float dt = u_const_interval;
#else
    float dt = u_spacing / max(abs(dot(w, u_normal)), 1e-6);  // per pixel (paper section 3.3)
#endif
    float sigma = sigma_t(v_world);
    if (!u_has_sun) {
        out_color = vec4(0.0, 0.0, 0.0, attenuation(sigma * dt));
        return;
    }
    vec2 uv = (vec2(dot(v_world, u_light_u), dot(v_world, u_light_v)) - u_light_lo) / u_light_size;
    vec4 t_sun = FETCH2D(u_shadow, uv);  // .x, or one channel per octave
#if SPREAD
    t_sun.yzw = FETCH2D(u_spread_light, uv).yzw;
#endif
    out_color = slice_terms(sigma, dt, u_light_interval, t_sun, dot(w, u_sun), u_back_to_front);
    out_color.rgb += diffusion_term(v_world, -w, sigma, dt, out_color.a);
}
#endif

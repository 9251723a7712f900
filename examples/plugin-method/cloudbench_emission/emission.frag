// Emission-absorption ray marching (cloudbench_emission): per pixel the view ray is clipped to the occupied box
// and its chord cut into u_steps equal intervals; each interval emits the unshadowed single scattering
// albedo E p(w . l) over its view path by the exact step, 1 - a (a = its view transmittance). common.glsl,
// spliced in before this file, gives sigma_t, attenuation, phase and box_hits_between.
uniform vec3 u_eye;
uniform vec3 u_cam_forward;
uniform vec3 u_cam_right;
uniform vec3 u_cam_up;
uniform vec2 u_screen_scale;  // (tan(fov/2) * aspect, tan(fov/2))
uniform vec2 u_resolution;    // pixels
uniform int u_steps;
uniform bool u_has_sun;
out vec4 out_color;

void main() {
    vec2 ndc = gl_FragCoord.xy / u_resolution * 2.0 - 1.0;
    vec3 w = normalize(u_cam_forward + ndc.x * u_screen_scale.x * u_cam_right + ndc.y * u_screen_scale.y * u_cam_up);
    vec2 hit = box_hits_between(u_eye, w, u_occupied_lo, u_occupied_hi);
    float h = max(hit.y - hit.x, 0.0) / float(u_steps);
    vec3 emitted = u_has_sun ? u_albedo * u_irradiance * phase(dot(w, u_sun)) : vec3(0.0);
    vec3 radiance = vec3(0.0);
    float T = 1.0;
    for (int k = 0; k < u_steps && h > 0.0; ++k) {
        float a = attenuation(sigma_t(u_eye + (hit.x + (float(k) + 0.5) * h) * w) * h);
        radiance += T * (1.0 - a) * emitted;
        T *= a;
    }
    out_color = vec4(radiance, T);
}

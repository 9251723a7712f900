// Light pass: the slice's attenuation along the sun's path between slices, multiplied into the shadow
// buffer by blending (dst = dst * src).
in vec3 v_world;
uniform float u_light_interval;  // d / cos(theta_s)
out vec4 out_attenuation;

void main() {
#if FLOOR
    out_attenuation = vec4(1.0 - 1e-3 * FETCH3D(u_volume, (v_world - u_box_min) / u_box_size).r);
#else
    out_attenuation = sun_attenuation(sigma_t(v_world) * u_light_interval);  // per octave channel
#endif
}

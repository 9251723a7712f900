// Light pass that spreads light sideways (docs/design.md §10): the light buffer after this slice is the
// buffer before it, each channel blurred by a kernel whose variance grows with the optical depth the
// light crosses here, times the slice's attenuation. The blur cannot be done by blending: the pass reads
// the buffer (u_light_before) and writes a second one, whose slice polygon light_copy.frag copies back.
// A five-tap kernel: weight w_c at +-r texels along each light-buffer axis, 1 - 2 w_u - 2 w_v at the
// centre, so its variance is 2 w r^2 per axis; over many slices the steps add up to a Gaussian.
in vec3 v_world;
uniform sampler2D u_light_before;
uniform float u_light_interval;  // sun path between slices
uniform vec4 u_spread_rate;      // per channel: variance per axis [texels^2 of the u axis] per unit optical depth
uniform float u_aspect2;         // (texel size along u / along v)^2: the same world variance on the v axis
uniform ivec2 u_tap;             // tap offsets r_u, r_v [texels]: every weight stays at or below 1/5
out vec4 out_light;

vec4 tap(ivec2 texel) {
    ivec2 last = textureSize(u_light_before, 0) - 1;
    return TEXEL2D(u_light_before, clamp(texel, ivec2(0), last));  // outside the buffer: no medium, sun 1
}

void main() {
    ivec2 at = ivec2(gl_FragCoord.xy);
    float sigma = sigma_t(v_world);
    vec4 centre = tap(at);
    vec4 along_u = tap(at + ivec2(u_tap.x, 0)) + tap(at - ivec2(u_tap.x, 0));
    vec4 along_v = tap(at + ivec2(0, u_tap.y)) + tap(at - ivec2(0, u_tap.y));
#if FLOOR
    out_light = vec4(1e-3 * sigma) + centre + along_u + along_v;
#else
    // the light crosses optical depth sigma x dl here: that many mean free paths of sideways spread
    vec4 variance_u = u_spread_rate * sigma * u_light_interval;
    vec4 w_u = variance_u / (2.0 * float(u_tap.x * u_tap.x));
    vec4 w_v = variance_u * u_aspect2 / (2.0 * float(u_tap.y * u_tap.y));
    vec4 blurred = (1.0 - 2.0 * w_u - 2.0 * w_v) * centre + w_u * along_u + w_v * along_v;
    out_light = blurred * sun_attenuation(sigma * u_light_interval);
#endif
}

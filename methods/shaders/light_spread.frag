// The spread pass (docs/design.md §10): the spread buffer after this slice is the buffer before it, each
// channel blurred by a kernel whose variance grows with the optical depth the light crosses here, times the
// slice's attenuation. A blur reads neighbours, so it cannot be done by blending: the pass reads the spread
// buffer (u_light_before) and writes its scratch copy, whose slice polygon light_copy.frag copies back.
// Five taps one texel apart: weight w at +-1 texel along each axis, 1 - 2 w_u - 2 w_v at the centre, so the
// pass adds variance 2 w per axis (texels^2) and, over many passes, a discrete diffusion; a slice that asks
// more than one pass can give is blurred in u_substeps passes, attenuated in the first.
in vec3 v_world;
uniform sampler2D u_light_before;
uniform float u_light_interval;  // sun path between slices
uniform vec4 u_spread_rate;      // per channel: variance per axis [texels^2 along u] per unit optical depth
uniform float u_aspect2;         // (texel size along u / along v)^2: the same world variance along v
uniform float u_substeps;        // passes this slice's blur is split into
uniform bool u_attenuate;        // the first of them also attenuates
out vec4 out_light;

vec4 tap(ivec2 texel) {
    ivec2 last = textureSize(u_light_before, 0) - 1;
    return TEXEL2D(u_light_before, clamp(texel, ivec2(0), last));  // the buffer's edge lies outside the box
}

void main() {
    ivec2 at = ivec2(gl_FragCoord.xy);
    float sigma = sigma_t(v_world);
    vec4 centre = tap(at);
    vec4 along_u = tap(at + ivec2(1, 0)) + tap(at - ivec2(1, 0));
    vec4 along_v = tap(at + ivec2(0, 1)) + tap(at - ivec2(0, 1));
#if FLOOR
    out_light = vec4(1e-3 * sigma) + centre + along_u + along_v;
#else
    // the light crosses optical depth sigma x dl here: that many mean free paths of sideways spread
    vec4 w_u = u_spread_rate * sigma * u_light_interval / (2.0 * u_substeps);
    vec4 w_v = w_u * u_aspect2;
    vec4 blurred = (1.0 - 2.0 * w_u - 2.0 * w_v) * centre + w_u * along_u + w_v * along_v;
    out_light = u_attenuate ? blurred * sun_attenuation(sigma * u_light_interval) : blurred;
#endif
}

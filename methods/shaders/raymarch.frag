// Ray marching (docs/design.md §9): per pixel, the view ray clipped to the occupied box and its chord cut into
// u_steps equal intervals (every ray samples the medium it crosses u_steps times, however thin the layer);
// per interval the extinction and the sun's transmittance are read at
// the sample point (its start for riemann and exact_step, its midpoint for exact) and composited with the
// slice methods' per-sample rule (slice_terms, with no light interval: the sample is where the sun is read).
//   SHADOW  0 = a secondary march of u_light_steps midpoint samples from the sample to the occupied box's exit toward
//               the sun; 1 = the light-transmittance volume u_light_volume, read trilinearly
//   JITTER  0 = interval boundaries at t0 + k h, h = chord / u_steps; 1 = shifted back by a per-pixel hash
//           in [0, 1) of h (one interval more)
//   PLACEMENT  1 = the u_steps intervals cut the ray's occupied length (the parts of its chord in occupied coarse
//           cells, joined), not its chord: the empty cells between are left out (they add nothing), so the
//           budget goes where the cloud is; a sample's position maps back along the occupied segments
//   SPARSE  1 = temporal amortisation's frame: march one pixel per block (methods/shaders/temporal.frag resolves)
//   SKIP    1 = at a sample in a coarse cell the occupancy grid marks empty, go on from the first interval whose
//           sample lies past the cell (the samples between read density 0 exactly, which the march skips anyway)
// A pass marches intervals u_first .. u_first + u_count - 1 and carries on from the state (radiance, T) of
// the pass before it: llvmpipe stops every loop of a shader once they have run 65535 iterations in all,
// so there the march is split into passes that each stay under it (methods/raymarch.py).
uniform vec3 u_eye;
uniform vec3 u_cam_forward;
uniform vec3 u_cam_right;
uniform vec3 u_cam_up;
uniform vec2 u_screen_scale;      // (tan(fov/2) * aspect, tan(fov/2))
uniform vec2 u_resolution;        // pixels
uniform int u_steps;              // intervals per chord
uniform int u_light_steps;
uniform float u_min_transmittance;  // stop a march once its transmittance is below this (0: never)
uniform bool u_has_sun;
uniform sampler3D u_light_volume;
uniform int u_first;              // the first interval this pass marches
uniform int u_count;              // how many at most
uniform bool u_has_prev;          // carry on from u_prev (radiance, T), else start at (0, 1)
uniform sampler2D u_prev;
#if SPARSE
uniform int u_block;              // temporal amortisation: fragment (i, j) marches pixel (i, j) x u_block + u_offset
uniform ivec2 u_offset;
#endif
out vec4 out_color;

float pixel_hash(uvec2 p) {  // a 24-bit integer hash, as a float in [0, 1)
    uint h = p.x * 1664525u + p.y * 1013904223u;
    h ^= h >> 16; h *= 0x7feb352du; h ^= h >> 15; h *= 0x846ca68bu; h ^= h >> 16;
    return float(h >> 8) * (1.0 / 16777216.0);
}

vec4 sun_transmittance(vec3 x) {  // .x, or one channel per octave
#if SHADOW == 1
    return FETCH3D(u_light_volume, (x - u_box_min) / u_box_size);
#else
    return sun_march(x, u_light_steps, u_min_transmittance);
#endif
}

void main() {
#if SPARSE
    vec2 pixel = floor(gl_FragCoord.xy) * float(u_block) + vec2(u_offset) + 0.5;  // the same ray as a full frame's
#else
    vec2 pixel = gl_FragCoord.xy;
#endif
    vec2 ndc = pixel / u_resolution * 2.0 - 1.0;
    vec3 w = normalize(u_cam_forward + ndc.x * u_screen_scale.x * u_cam_right + ndc.y * u_screen_scale.y * u_cam_up);
    vec2 hit = box_hits_between(u_eye, w, u_occupied_lo, u_occupied_hi);
    float t0 = hit.x, t1 = hit.y;
#if PLACEMENT
    // s: length along the ray counted in occupied cells only; [0, span] is what the intervals cut
    int walk = u_occupancy_dims.x + u_occupancy_dims.y + u_occupancy_dims.z + 3;
    float span = 0.0;
    bool occupied;
    for (float t = t0, i = 0.0; i < float(walk) && t < t1; i += 1.0) {
        float e = segment_end(u_eye, w, t, t1, occupied);
        span += occupied ? e - t : 0.0;
        t = e;
    }
    // the cursor: the segment [seg_t, seg_end) of the ray, starting at occupied length seg_s
    float seg_t = t0, seg_s = 0.0;
    float seg_end = t1 > t0 ? segment_end(u_eye, w, t0, t1, occupied) : t1;
    bool seg_occupied = occupied;
#else
    float span = t1 - t0;
#endif
    float h = span / float(u_steps);  // world units, this ray's own
    vec4 state = u_has_prev ? TEXEL2D(u_prev, ivec2(gl_FragCoord.xy)) : vec4(0.0, 0.0, 0.0, 1.0);
    vec3 radiance = state.rgb;
    float T = state.a;
#if JITTER == 1
    float jitter = pixel_hash(uvec2(pixel));
#else
    float jitter = 0.0;
#endif
    int n = t1 > t0 && span > 0.0 ? u_steps + int(jitter > 0.0) : 0;
    n = T < u_min_transmittance ? 0 : min(n, u_first + u_count);  // an earlier pass may have stopped the ray
    float cos_theta = dot(w, u_sun);
    for (int k = u_first; k < n; ++k) {
#if PLACEMENT
        float a = max(0.0, (float(k) - jitter) * h);  // in occupied length
        float b = min(span, (float(k) + 1.0 - jitter) * h);
        float dt = b - a;
        if (dt <= 0.0) continue;
#if INTEGRATION == 2
        float s = 0.5 * (a + b);
#else
        float s = a;
#endif
        // move the cursor to the occupied segment holding s (segments only ahead: s grows with k)
        for (int i = 0; i < walk && !(seg_occupied && s < seg_s + (seg_end - seg_t)) && seg_t < t1; ++i) {
            seg_s += seg_occupied ? seg_end - seg_t : 0.0;
            seg_t = seg_end;
            seg_end = segment_end(u_eye, w, seg_t, t1, seg_occupied);
        }
        vec3 x = u_eye + min(seg_t + (s - seg_s), t1) * w;
#else
        float a = max(t0, t0 + (float(k) - jitter) * h);
        float b = min(t1, t0 + (float(k) + 1.0 - jitter) * h);
        float dt = b - a;
        if (dt <= 0.0) continue;
#if INTEGRATION == 2
        vec3 x = u_eye + 0.5 * (a + b) * w;
#else
        vec3 x = u_eye + a * w;
#endif
#endif
        float sigma = sigma_t(x);
        if (sigma <= 0.0) {  // vacuum: nothing attenuates, nothing scatters, no sun march (exact)
#if SKIP && !PLACEMENT
            // and where the sample's whole coarse cell is empty, go on from the least k' whose unclipped sample
            // t0 + (k' + o - jitter) h is at or past the cell's exit (o = 1/2 for the midpoint, 0 for the start):
            // the intervals between have their samples in [x, exit), inside the cell
            float run = empty_run(x, w);
#if INTEGRATION == 2
            float along = 0.5 * (a + b), o = 0.5;
#else
            float along = a, o = 0.0;
#endif
            if (run >= 0.0) k = max(k, int(ceil((along + run - t0) / h + jitter - o)) - 1);
#endif
            continue;
        }
        if (u_has_sun) {
            vec4 ca = slice_terms(sigma, dt, 0.0, sun_transmittance(x), cos_theta, true);
            ca.rgb += diffusion_term(x, -w, sigma, dt, ca.a);
            radiance += T * ca.rgb;
            T *= ca.a;
        } else {
            T *= attenuation(sigma * dt);
        }
        if (T < u_min_transmittance) break;  // early ray termination: the rest adds at most T x the source
    }
    out_color = vec4(radiance, T);
}

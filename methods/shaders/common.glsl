// Shared by every GL method's shaders: the scene model's density lookup, the phase function, and the
// per-sample rules of docs/design.md §3 and §9. Compile-time options come as #defines from methods/gl_method.py:
//   ATTENUATION  0 = exp(-sigma dt), 1 = linear 1 - sigma dt (explicit Euler: negative once sigma dt > 1)
//   INTEGRATION  0 = riemann (the paper), 1 = exact_step, 2 = exact (exact step, sun half an interval in),
//                3 = analytic (view and sun exponentials both integrated over the interval)
//   PHASE        0 = isotropic, 1 = Henyey-Greenstein, 2 = two HG lobes, 3 = a table (Mie: cloudbench/scene/mie.py,
//                its PHASE_TABLE_SIZE values in rows of PHASE_TABLE_WIDTH texels; model.py's PHASES, by index)
//   OCTAVES      0 = single scattering; N = 1..4 octaves of multiple scattering (docs/design.md §10), their
//                sun transmittances in the channels of the light buffer, volume or march
//   KNISS        Kniss et al. 2003's indirect term (slice methods): channel 0 the direct sun, channels 1-3
//                the blurred, chromatically attenuated indirect light (docs/design.md §10)
//   DIFFUSION    multiple scattering by grid diffusion (docs/design.md §14): every sample adds albedo x
//                phi_d / (4 pi), phi_d from one fetch of the solved fluence (diffusion_term)
//   DIFFUSION_P1 anisotropic phase: also 3 g F . w / (4 pi), F from three more fetches (the flux's components)
//   COUNT_FETCHES  the counting frame's variant (methods/gl_method.py): every fetch through FETCH3D,
//                FETCH2D, LOAD3D or TEXEL2D is counted, and a wrapper main adds the counts to cost_counts
//   FLOOR        the fill-rate floor variant: the shader does only its fetches and writes

//   SKIP         empty-space skipping (the ray marcher, docs/design.md §9): marches jump over coarse cells the
//                occupancy grid u_occupancy marks empty, to the first of their samples past the cell
//   OCCUPANCY    the occupancy grid's uniforms and walk without SKIP's jumps (the march's step placement, the
//                temporal resolve's front depth)
//   LIGHT_SPACING  the secondary (sun) march's intervals: 0 = equal, 1 = quadratic (interval j of N spans
//                path x [(j/N)^2, ((j+1)/N)^2]: short near the sample, long toward the sun; docs/design.md §9)
#ifndef SKIP
#define SKIP 0
#endif
#ifndef LIGHT_SPACING
#define LIGHT_SPACING 0
#endif
#ifndef OCCUPANCY
#define OCCUPANCY 0
#endif

#if COUNT_FETCHES
layout(std430, binding = 7) buffer CostCounts { uint cost_counts[]; };  // per program: invocations, 3-D, 2-D
uniform int u_count_slot;
uint cost_fetch3d = 0u;
uint cost_fetch2d = 0u;
#define FETCH3D(s, p) (cost_fetch3d++, texture(s, p))
#define FETCH2D(s, p) (cost_fetch2d++, texture(s, p))
#define LOAD3D(i, p) (cost_fetch3d++, imageLoad(i, p))
#define TEXEL2D(s, p) (cost_fetch2d++, texelFetch(s, p, 0))
#define TEXEL3D(s, p) (cost_fetch3d++, texelFetch(s, p, 0))
#else
#define FETCH3D(s, p) texture(s, p)
#define FETCH2D(s, p) texture(s, p)
#define LOAD3D(i, p) imageLoad(i, p)
#define TEXEL2D(s, p) texelFetch(s, p, 0)
#define TEXEL3D(s, p) texelFetch(s, p, 0)
#endif

uniform sampler3D u_volume;      // density at cell centres, LINEAR + CLAMP_TO_EDGE = the scene model
uniform vec3 u_box_min;
uniform vec3 u_box_size;
uniform vec3 u_occupied_lo;     // the occupied box (the scene model's): outside it the density is exactly 0
uniform vec3 u_occupied_hi;
uniform float u_extinction;      // sigma_t per world unit at density 1
uniform vec3 u_albedo;
uniform vec3 u_irradiance;       // sun E, on a plane perpendicular to the rays
uniform vec3 u_sun;              // l, toward the sun
uniform float u_hg_g;       // HG's asymmetry; two_hg: the first lobe's
uniform float u_hg_g2;      // two_hg: the second lobe's asymmetry
uniform float u_hg_weight;  // two_hg: the first lobe's weight
uniform float u_mean_cosine;  // the phase function's mean cosine g (the P1 term's)
#if PHASE == 3
uniform sampler2D u_phase_table;  // p [1/sr] at cos theta = -1 + 2 i / (PHASE_TABLE_SIZE - 1), one float a texel
#endif
uniform vec3 u_octave;           // (a, b, c) of the octaves: scattering, sun extinction, anisotropy per octave
uniform vec4 u_light_extinction; // per light channel: the scale of sigma_t on its sun path (1 single)
uniform float u_indirect;        // KNISS: the indirect term scatters albedo x this of what it extinguishes

const float PI = 3.14159265358979;

#if DIFFUSION
uniform sampler3D u_diffusion;   // phi_d rgb [W m^-2]: the fluence of light scattered at least once, E in it
uniform vec3 u_diffusion_lo;     // world box of the solve grid (texel centres at cell centres; LINEAR + CLAMP)
uniform vec3 u_diffusion_size;
#endif
#if DIFFUSION_P1
uniform sampler3D u_diffusion_flux_x;  // F = -D grad phi + 3 D S1, per channel: its x, y and z components
uniform sampler3D u_diffusion_flux_y;
uniform sampler3D u_diffusion_flux_z;
#endif

// The multiple-scattering term of an interval at x (docs/design.md §14): sigma_s phi_d / (4 pi), isotropic;
// with an anisotropic phase the P1 field's in-scattering sigma_s (phi_d + 3 g F . w) / (4 pi), w the direction
// toward the eye (§14.3), clamped at 0 where the P1 closure would emit negative light (3 g |F| > phi: the
// milne limiter bounds |F| by phi / sqrt(3), so 3 g |F| can exceed phi where g > 0.58); over the interval's view path by the exact step, (1 - a) / sigma_t
// (Riemann: dt); zero without DIFFUSION.
vec3 diffusion_term(vec3 x, vec3 toward_eye, float sigma, float dt, float a) {
#if DIFFUSION
    vec3 at = (x - u_diffusion_lo) / u_diffusion_size;
    vec3 phi = FETCH3D(u_diffusion, at).rgb;
#if DIFFUSION_P1
    phi += 3.0 * u_mean_cosine * (FETCH3D(u_diffusion_flux_x, at).rgb * toward_eye.x +
                           FETCH3D(u_diffusion_flux_y, at).rgb * toward_eye.y +
                           FETCH3D(u_diffusion_flux_z, at).rgb * toward_eye.z);
    phi = max(phi, vec3(0.0));
#endif
#if INTEGRATION == 0
    float weight = sigma * dt;
#else
    float weight = 1.0 - a;
#endif
    return u_albedo * phi * (weight / (4.0 * PI));
#else
    return vec3(0.0);
#endif
}

// The fetch of diffusion_term alone, for the FLOOR variants (0 without DIFFUSION)
float diffusion_fetch(vec3 x) {
#if DIFFUSION
    vec3 at = (x - u_diffusion_lo) / u_diffusion_size;
    float t = FETCH3D(u_diffusion, at).r;
#if DIFFUSION_P1
    t += FETCH3D(u_diffusion_flux_x, at).r + FETCH3D(u_diffusion_flux_y, at).r + FETCH3D(u_diffusion_flux_z, at).r;
#endif
    return t;
#else
    return 0.0;
#endif
}

float sigma_t(vec3 x) {
    return u_extinction * FETCH3D(u_volume, (x - u_box_min) / u_box_size).r;
}

float attenuation(float optical_depth) {
#if ATTENUATION == 1
    return 1.0 - optical_depth;
#else
    return exp(-optical_depth);
#endif
}

float henyey_greenstein(float cos_theta, float g) {
    return (1.0 - g * g) / (4.0 * PI * pow(1.0 + g * g - 2.0 * g * cos_theta, 1.5));
}

// The phase function with every lobe's asymmetry times `scale` (the octaves' c^i; 0: isotropic), cos_theta =
// w . l, w the view ray direction (Medium.phase_value)
float phase_scaled(float cos_theta, float scale) {
#if PHASE == 3
    // linear in cos theta between the table's entries (mie.interpolate); no lobes to scale, so blended toward
    // isotropic, which scales every moment alike (Medium.phase_value)
    float x = (clamp(cos_theta, -1.0, 1.0) + 1.0) * (0.5 * float(PHASE_TABLE_SIZE - 1));
    int i = min(int(x), PHASE_TABLE_SIZE - 2);
    float a = TEXEL2D(u_phase_table, ivec2(i % PHASE_TABLE_WIDTH, i / PHASE_TABLE_WIDTH)).r;
    float b = TEXEL2D(u_phase_table, ivec2((i + 1) % PHASE_TABLE_WIDTH, (i + 1) / PHASE_TABLE_WIDTH)).r;
    return scale * mix(a, b, x - float(i)) + (1.0 - scale) / (4.0 * PI);
#elif PHASE == 1
    return henyey_greenstein(cos_theta, u_hg_g * scale);
#elif PHASE == 2
    return u_hg_weight * henyey_greenstein(cos_theta, u_hg_g * scale)
           + (1.0 - u_hg_weight) * henyey_greenstein(cos_theta, u_hg_g2 * scale);
#else
    return 1.0 / (4.0 * PI);
#endif
}

float phase(float cos_theta) {
    return phase_scaled(cos_theta, 1.0);
}

// The sun's attenuation over an optical depth, per light channel: channel i with extinction x
// u_light_extinction[i] (b^i for octave i, the indirect extinctions for KNISS; channel 0 is single
// scattering's), or the one value in every channel.
vec4 sun_attenuation(float optical_depth) {
#if OCTAVES || KNISS
    vec4 tau = optical_depth * u_light_extinction;
#if ATTENUATION == 1
    return 1.0 - tau;
#else
    return exp(-tau);
#endif
#else
    return vec4(attenuation(optical_depth));
#endif
}

// (entry clipped at 0, exit) of o + t d through the box [box_lo, box_hi]; a miss has exit <= entry
vec2 box_hits_between(vec3 o, vec3 d, vec3 box_lo, vec3 box_hi) {
    vec3 inv = 1.0 / mix(d, vec3(1e-12), lessThan(abs(d), vec3(1e-12)));
    vec3 ta = (box_lo - o) * inv, tb = (box_hi - o) * inv;
    vec3 lo = min(ta, tb), hi = max(ta, tb);
    return vec2(max(max(max(lo.x, lo.y), lo.z), 0.0), min(min(hi.x, hi.y), hi.z));
}

// the same through the scene's box
vec2 box_hits(vec3 o, vec3 d) {
    return box_hits_between(o, d, u_box_min, u_box_min + u_box_size);
}

#if SKIP || OCCUPANCY
uniform sampler3D u_occupancy;    // per coarse cell, the largest density a sample in it can read (occupancy.comp)
uniform ivec3 u_occupancy_dims;
uniform vec3 u_occupancy_cell;    // world size of a coarse cell

// How far o + t d, from t = 0, stays in the coarse cell of o where that cell is empty (every sample in it reads
// density 0 exactly); -1 where it is occupied. A march at a sample there jumps to its first sample past the cell.
float empty_run(vec3 o, vec3 d) {
    ivec3 c = clamp(ivec3(floor((o - u_box_min) / u_occupancy_cell)), ivec3(0), u_occupancy_dims - 1);
    if (TEXEL3D(u_occupancy, c).r > 0.0) return -1.0;
    vec3 lo = u_box_min + vec3(c) * u_occupancy_cell;
    return box_hits_between(o, d, lo, lo + u_occupancy_cell).y;
}

// Where the segment of o + t w from t leaves the coarse cell it enters at t (at most t1), and whether that cell is
// occupied. The point is taken a hair past t, into the cell the ray enters there (1e-4 of a cell: tens of float
// steps of t at the distances of a scene, so the point is never rounded back onto the face it crossed).
float segment_end(vec3 o, vec3 w, float t, float t1, out bool occupied) {
    float nudge = 1e-4 * min(min(u_occupancy_cell.x, u_occupancy_cell.y), u_occupancy_cell.z);
    vec3 x = o + (t + nudge) * w;
    ivec3 c = clamp(ivec3(floor((x - u_box_min) / u_occupancy_cell)), ivec3(0), u_occupancy_dims - 1);
    occupied = TEXEL3D(u_occupancy, c).r > 0.0;
    vec3 lo = u_box_min + vec3(c) * u_occupancy_cell;
    return min(t + nudge + box_hits_between(x, w, lo, lo + u_occupancy_cell).y, t1);
}
#endif

// The sun's transmittance at x inside the box: `steps` midpoint samples from x to the box exit toward the
// sun, stopped once below min_t (the rest could only lower it, by less than itself). A uniform count:
// with a compile-time count of 32 or fewer Mesa unrolls the loop and the shader runs 2.5-5x slower.
// Per octave channel (sun_attenuation); it stops once every channel in use is below min_t.
// LIGHT_SPACING 1: interval j of `steps` is path x [(j/steps)^2, ((j+1)/steps)^2], its midpoint sampled. The
// intervals near x, where the optical depth so far is small and the transmittance most sensitive to it, are
// the shortest: at fig4's size 20 such samples are more accurate than 32 equal ones (design §9).
vec4 sun_march(vec3 x, int steps, float min_t) {
    // to where the sun's ray leaves the occupied box (beyond it nothing attenuates); a ray that misses it has
    // exit <= 0 and T = 1; rounding may put x just outside a face
    float path = max(box_hits_between(x, u_sun, u_occupied_lo, u_occupied_hi).y, 0.0);
#if LIGHT_SPACING
    float unit = path / float(steps * steps);  // interval j is (2j + 1) units long, its midpoint (j^2 + j + 1/2)
#else
    float unit = path / float(steps);  // every interval one unit, midpoint j + 1/2
#endif
    vec4 t = vec4(1.0);
#if SKIP
    if (unit <= 0.0) return t;
#endif
    for (int j = 0; j < steps; ++j) {
#if LIGHT_SPACING
        float s = (float(j * j + j) + 0.5) * unit, ds = float(2 * j + 1) * unit;
#else
        float s = (float(j) + 0.5) * unit, ds = unit;
#endif
        vec3 p = x + s * u_sun;
        float sigma = sigma_t(p);
        if (sigma <= 0.0) {  // attenuates by exp(0) = 1
#if SKIP && !LIGHT_SPACING
            // and where its whole cell is empty, so do the cell's other samples: go on from the first past it, the
            // least j' with (j' + 1/2) ds >= (j + 1/2) ds + run (the loop's ++j makes j' - 1 the next; at least
            // j + 1). A sample skipped by rounding lies within a rounding of the cell's face, where the trilinear
            // footprint is still the cell's. Quadratic intervals take no jumps: their far intervals are long, so
            // an empty cell holds few of their samples, and the walk to its face cost more than the fetches it
            // saved (a variant with the jumps, not kept: 0.68 of today's fig4 frame against 0.40 without).
            float run = empty_run(p, u_sun);
            if (run >= 0.0) j = max(j, int(ceil(float(j) + run / ds)) - 1);
#endif
            continue;
        }
        t *= sun_attenuation(sigma * ds);
        float live = t.x;  // the octaves' sun paths have less extinction: the last channel in use lasts longest
#if OCTAVES > 1
        live = max(live, t[OCTAVES - 1]);
#endif
        if (live < min_t) break;
    }
    return t;
}

// (1 - exp(-z)) / z, stable near 0
float one_minus_exp_over(float z) {
    return z < 1e-4 ? 1.0 - 0.5 * z : (1.0 - exp(-z)) / z;
}

// One octave's scattered radiance of one interval toward the eye, before the view attenuation of the
// intervals between it and the eye. sigma: extinction at the sample; dt: eye path in the interval; dl: sun
// path in the interval; t_sun: sun transmittance where the light enters the interval; back_to_front: the
// eye is on the far side of the interval from the sun (case (a)), else on the same side (case (b)); a: the
// interval's view transmittance. The octave scatters albedo x `scatter` of what it extinguishes, its sun
// path inside the interval has extinction sigma x `sun_scale` and its phase's asymmetries are `phase_scale`
// times the medium's; single scattering is (1, 1, 1).
vec3 scattered(float sigma, float dt, float dl, float t_sun, float cos_theta, bool back_to_front, float a,
               float scatter, float sun_scale, float phase_scale) {
    vec3 source = u_albedo * scatter * phase_scaled(cos_theta, phase_scale) * u_irradiance;
#if INTEGRATION == 0
    return source * sigma * dt * t_sun;
#elif INTEGRATION == 1
    return source * (1.0 - a) * t_sun;
#elif INTEGRATION == 2
    return source * (1.0 - a) * t_sun * attenuation(0.5 * sigma * sun_scale * dl);
#else
    // Constant sigma inside the interval, depth u in [0, d] from the sun side: sun exp(-sigma u / cos_s),
    // eye exp(-sigma (d - u) / cos_v) (eye beyond the far side) or exp(-sigma u / cos_v) (same side).
    float x = sigma * sun_scale * dl, y = sigma * dt;  // optical thickness along sun and eye paths
    float f = back_to_front ? y * exp(-min(x, y)) * one_minus_exp_over(abs(x - y))
                            : y * one_minus_exp_over(x + y);
    return source * f * t_sun;
#endif
}

// Returns (C, a): C the scattered RGB of the interval, a its view transmittance. Single scattering reads
// t_sun.x; with OCTAVES = N (Wrenninge 2013's octaves, docs/design.md §10) octave i reads t_sun[i], the
// sun's transmittance with extinction x b^i, and scatters with a^i and every lobe's anisotropy x c^i.
vec4 slice_terms(float sigma, float dt, float dl, vec4 t_sun, float cos_theta, bool back_to_front) {
    float a = attenuation(sigma * dt);
#if OCTAVES
    vec3 c = vec3(0.0);
    float scatter = 1.0, sun_scale = 1.0, phase_scale = 1.0;
    for (int i = 0; i < OCTAVES; ++i) {
        c += scattered(sigma, dt, dl, t_sun[i], cos_theta, back_to_front, a, scatter, sun_scale, phase_scale);
        scatter *= u_octave.x;
        sun_scale *= u_octave.y;
        phase_scale *= u_octave.z;
    }
#elif KNISS
    // The direct sun with the phase function, plus the indirect light, scattered isotropically (Kniss:
    // the indirect light has lost its direction) with its own per-channel sun-path extinction.
    vec3 c = scattered(sigma, dt, dl, t_sun.x, cos_theta, back_to_front, a, 1.0, 1.0, 1.0);
    for (int k = 0; k < 3; ++k)
        c[k] += scattered(sigma, dt, dl, t_sun[k + 1], cos_theta, back_to_front, a, u_indirect,
                          u_light_extinction[k + 1], 0.0)[k];
#else
    vec3 c = scattered(sigma, dt, dl, t_sun.x, cos_theta, back_to_front, a, 1.0, 1.0, 1.0);
#endif
    return vec4(c, a);
}

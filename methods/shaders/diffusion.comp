// The grid diffusion solve of multiple scattering (docs/design.md §14; methods/diffusion.py is the CPU
// reference of every pass). Cell-centred cells of k^3 voxels; per RGB channel, phi is the fluence of light
// scattered at least once, with E in it. PASS selects the dispatch:
//   0 MEDIUM       per cell: sigma_t (the mean of its voxels) and the source sigma_s E T_sun (the mean over its
//                  voxels, a march toward the sun from each)
//   1 COEFFICIENT  per cell: the flux limiter's D from the current phi (lagged)
//   2 SWEEP        red-black over-relaxation, the cells of colour u_colour, in place
//   3 RESIDUAL     per cell: source - A phi at the current D
//   4 FLUX         per cell: F = -D grad phi + 3 D S1, per channel, for the view's P1 term (anisotropic phase)
//   5 DAMP         per cell: D = sqrt(D_lagged D), the geometric mean of the D the last sweeps used and the
//                  limiter's new one (once the lagged fixed point has stopped converging: diffusion.py)
// The multigrid solve's passes (methods/multigrid_gl.py; methods/multigrid.py is their numpy reference, pass for
// pass). A coarse level's arrays are images: x, b and r of its dims, and its 27-point stencil three times as large
// on each axis (the entry of cell c to its neighbour c + o, o in {-1, 0, 1}^3, at 3 c + o + 1); Anderson's
// history is one image per step, twice the fine grid's width (x at c, f at c + (u_history_width, 0, 0)). Images,
// not buffers: on llvmpipe a buffer's loads took 3 times an image's (docs/probes/gl_storage.py). Each pass declares only the images it uses,
// at most 8 units (the units of methods/multigrid_gl.py's UNITS).
//   6 STENCIL_FINE   per level-1 cell: R A P from the fine 7-point operator (the D and medium images)
//   7 STENCIL        per cell of level k + 1: R A P from level k's 27-point stencil
//   8 RESTRICT_FINE  per level-1 cell: b = the sum of its children's residuals (the residual image)
//   9 RESTRICT       per cell of level k + 1: b = the sum of its children's r on level k
//  10 SMOOTH         Gauss-Seidel on level k, the cells of colour u_colour ((i, j, k) mod 2 as 3 bits)
//  11 RESIDUAL_LEVEL per cell of level k: r = b - A x
//  12 PROLONG        per cell of level k: x += P e (e: level k + 1's x)
//  13 PROLONG_FINE   per fine cell: phi = max(phi + P e, 0) (e: level 1's x)
//  14 COARSEST       one invocation: x = 0, then COARSEST_SWEEPS Gauss-Seidel sweeps of the coarsest level
//  15 SAVE           per fine cell: the history's newest x = phi (Anderson mixing)
//  16 MIXING_DOTS    per run of u_run fine cells along x: f = phi - x_m (the map's step), stored as the history's
//                    newest f; the run's sums of dF_i . dF_j and dF_i . f (dF_i = f_(i+1) - f_i), per channel, to
//                    u_partials
//  17 MIX            per fine cell: phi = max(x_m + beta f - sum_i gamma_i (dX_i + beta dF_i), 0)
//  18 SMOOTH_SMALL   one workgroup: u_sweeps Gauss-Seidel sweeps of a small level, every colour (from x = 0 where
//                    u_from_zero)
//  19 ZERO_LEVEL     per cell of level k: x = 0
// With an anisotropic phase function the first-collision source has a first moment S1 = g S0 l (l the direction
// the sun's light travels): the right-hand side is S0 - div(3 D S1), face values of S1 the mean of two cells'.
#define MEDIUM 0
#define COEFFICIENT 1
#define SWEEP 2
#define RESIDUAL 3
#define FLUX 4
#define DAMP 5
#define STENCIL_FINE 6
#define STENCIL 7
#define RESTRICT_FINE 8
#define RESTRICT 9
#define SMOOTH 10
#define RESIDUAL_LEVEL 11
#define PROLONG 12
#define PROLONG_FINE 13
#define COARSEST 14
#define SAVE 15
#define MIXING_DOTS 16
#define MIX 17
#define SMOOTH_SMALL 18
#define ZERO_LEVEL 19

layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(rgba32f, binding = 0) uniform image3D u_medium;       // (sigma_t, source rgb)
layout(rgba32f, binding = 1) uniform image3D u_fluence;      // phi rgb
layout(rgba32f, binding = 2) uniform image3D u_coefficient;  // D rgb
#if PASS == RESIDUAL || PASS == RESTRICT_FINE
layout(rgba32f, binding = 3) uniform image3D u_residual;     // source - A phi
#endif
#if PASS == FLUX
layout(rgba32f, binding = 4) uniform writeonly image3D u_flux_x;  // F . e_x per channel
layout(rgba32f, binding = 5) uniform writeonly image3D u_flux_y;
layout(rgba32f, binding = 6) uniform writeonly image3D u_flux_z;
#endif
#if PASS == COEFFICIENT || PASS == DAMP
layout(rgba32f, binding = 7) uniform image3D u_coefficient_lagged;  // the D of the last sweeps (DAMP)
#endif
// the multigrid passes' images (methods/multigrid_gl.py's UNITS): level k's, level k + 1's, Anderson's history
#if PASS == STENCIL || PASS == SMOOTH || PASS == RESIDUAL_LEVEL || PASS == COARSEST || PASS == SMOOTH_SMALL
layout(rgba32f, binding = 4) uniform image3D u_level_stencil;
#endif
#if PASS == SMOOTH || PASS == RESIDUAL_LEVEL || PASS == COARSEST || PASS == SMOOTH_SMALL || PASS == PROLONG || PASS == ZERO_LEVEL
layout(rgba32f, binding = 5) uniform coherent image3D u_level_x;  // coherent: SMOOTH_SMALL's invocations read each other's
#endif
#if PASS == SMOOTH || PASS == RESIDUAL_LEVEL || PASS == COARSEST || PASS == SMOOTH_SMALL
layout(rgba32f, binding = 6) uniform image3D u_level_b;
#endif
#if PASS == RESIDUAL_LEVEL || PASS == RESTRICT
layout(rgba32f, binding = 7) uniform image3D u_level_r;
#endif
#if PASS == STENCIL_FINE || PASS == STENCIL
layout(rgba32f, binding = 5) uniform image3D u_coarser_stencil;
#endif
#if PASS == RESTRICT_FINE || PASS == RESTRICT
layout(rgba32f, binding = 6) uniform image3D u_coarser_b;
#endif
#if PASS == PROLONG || PASS == PROLONG_FINE
layout(rgba32f, binding = 4) uniform image3D u_coarser_x;
#endif
#if PASS == SAVE || PASS == MIXING_DOTS || PASS == MIX
layout(rgba32f, binding = 3) uniform image3D u_history0;  // Anderson's steps, oldest first (u_m + 1 of them)
layout(rgba32f, binding = 4) uniform image3D u_history1;
layout(rgba32f, binding = 5) uniform image3D u_history2;
#endif
uniform ivec3 u_grid_dims;
uniform ivec3 u_voxel_lo;       // voxel index of cell 0's first voxel (negative in the padding)
uniform int u_cell_voxels;      // k
uniform vec3 u_grid_lo;         // world position of the grid's low corner
uniform vec3 u_cell;            // world size of a cell per axis
uniform int u_sun_steps;
uniform float u_sun_step_length;  // world units
uniform float u_free_streaming;  // c: the limiter's flux tends to phi / c (sqrt 3 Milne, 2 Marshak, 1 Levermore-Pomraning);
                                 // 0 = classical D = 1 / (3 max(sigma_tr, u_sigma_floor))
uniform float u_sigma_floor;
uniform float u_d_max;          // cap on D where neither medium nor gradient bounds it
// u_mean_cosine (common.glsl), g of the phase function (0 isotropic): sigma_tr = sigma_a + sigma_s (1 - g)
uniform int u_colour;
uniform float u_omega;


bool inside(ivec3 c) {
    return all(greaterThanEqual(c, ivec3(0))) && all(lessThan(c, u_grid_dims));
}

vec3 phi_at(ivec3 c) { return imageLoad(u_fluence, c).rgb; }
vec3 d_at(ivec3 c) { return imageLoad(u_coefficient, c).rgb; }

// d phi / d x_axis at the cell centre: central differences, one-sided at the grid's faces
vec3 phi_gradient(ivec3 c, int axis) {
    if (u_grid_dims[axis] == 1) return vec3(0.0);
    ivec3 lo = c, hi = c;
    lo[axis] = max(c[axis] - 1, 0);
    hi[axis] = min(c[axis] + 1, u_grid_dims[axis] - 1);
    return (phi_at(hi) - phi_at(lo)) / (float(hi[axis] - lo[axis]) * u_cell[axis]);
}

// the largest phi of the cell and its six face neighbours (clamped at the grid's faces, as phi_gradient)
vec3 phi_neighbourhood_max(ivec3 c) {
    vec3 out_max = phi_at(c);
    for (int axis = 0; axis < 3; ++axis) {
        ivec3 lo = c, hi = c;
        lo[axis] = max(c[axis] - 1, 0);
        hi[axis] = min(c[axis] + 1, u_grid_dims[axis] - 1);
        out_max = max(out_max, max(phi_at(lo), phi_at(hi)));
    }
    return out_max;
}

// (coth x - 1/x) / x: lambda of Levermore-Pomraning at x; a series below 0.5, where the closed form cancels
float lambda_lp(float x) {
    if (x < 0.5) {
        float x2 = x * x;
        return 1.0 / 3.0 + x2 * (-1.0 / 45.0 + x2 * (2.0 / 945.0 + x2 * (-1.0 / 4725.0 + x2 * 2.0 / 93555.0)));
    }
    return (1.0 / tanh(min(x, 40.0)) - 1.0 / x) / x;
}

// The cell's 7-point stencil of A, per channel: the diagonal (harmonic-mean face D / h^2 to each neighbour,
// Marshak's 2 D / (h (4 D + h)) at the grid's outer faces, sigma_a) and the weight w of each neighbour (-x, +x,
// -y, +y, -z, +z; A's entry is -w, 0 beyond the grid), with each face's D (the cell's own at an outer face).
void stencil7(ivec3 c, vec3 sigma_a, out vec3 diag, out vec3 own, out vec3 w[6], out vec3 d_face[6]) {
    vec3 dc = d_at(c);
    diag = sigma_a;
    own = sigma_a;  // the diagonal less the neighbours' weights, summed apart: A phi = own phi + sum w (phi - phi_n)
    for (int axis = 0; axis < 3; ++axis) {
        float h = u_cell[axis];
        for (int side = 0; side < 2; ++side) {
            ivec3 n = c;
            n[axis] += 2 * side - 1;
            int f = 2 * axis + side;
            if (inside(n)) {
                vec3 dn = d_at(n);
                d_face[f] = 2.0 * dc * dn / max(dc + dn, vec3(1e-30));
                w[f] = d_face[f] / (h * h);
                diag += w[f];
            } else {
                d_face[f] = dc;
                w[f] = vec3(0.0);
                vec3 marshak = 2.0 * dc / (h * (4.0 * dc + h));
                diag += marshak;
                own += marshak;
            }
        }
    }
}

// The cell's row of A phi = b, per channel: the diagonal, the off-diagonal sum over the neighbours' phi,
// b = S0 - div(3 D S1) (the divergence only with an anisotropic phase; vacuum beyond the grid), and A phi itself
// summed as own phi + sum w (phi - phi_n). The residual takes that last: diag phi - off cancels in float32 where
// D / h^2 phi is far larger than the source, and on the suite's stratus deck 708 cells across its rounding alone
// was 6.9e-4 of |S0| against the tolerance of 1e-3, the differences' 2.6e-7 (docs/design.md §14.5).
void row(ivec3 c, vec3 sigma_a, vec3 s0, out vec3 diag, out vec3 off, out vec3 rhs, out vec3 a_phi) {
    vec3 w[6], d_face[6], own;
    stencil7(c, sigma_a, diag, own, w, d_face);
    vec3 beam = -u_sun * u_mean_cosine;  // S1 / S0 = g l
    vec3 phi = phi_at(c);
    off = vec3(0.0);
    a_phi = own * phi;
    rhs = s0;
    for (int f = 0; f < 6; ++f) {
        int axis = f / 2, side = 2 * (f % 2) - 1;
        ivec3 n = c;
        n[axis] += side;
        vec3 s0_n = vec3(0.0);
        if (inside(n)) {
            vec3 phi_n = phi_at(n);
            off += w[f] * phi_n;
            a_phi += w[f] * (phi - phi_n);
            s0_n = imageLoad(u_medium, n).yzw;
        }
        if (u_mean_cosine != 0.0)
            rhs -= float(side) * 3.0 * d_face[f] * 0.5 * (s0 + s0_n) * beam[axis] / u_cell[axis];
    }
}


// ---------------------------------------------------------------------------- multigrid (methods/multigrid_gl.py)
#if PASS == MIXING_DOTS
layout(std430, binding = 8) buffer Partials { vec4 u_partials[]; };  // each workgroup's MIXING_TERMS sums
#endif
uniform ivec3 u_level_dims;    // level k (the fine grid's dims for the _FINE passes, SAVE and the mixing)
uniform ivec3 u_coarser_dims;  // level k + 1
uniform int u_history_width;   // where f starts in a history image (the fine grid's x extent)
uniform int u_m;               // Anderson: the history's earlier steps (0 to 2)
uniform float u_beta;          // Anderson: the step's relaxation
uniform vec3 u_gamma0;         // Anderson: the least-squares coefficients, per channel
uniform vec3 u_gamma1;
uniform int u_sweeps;          // SMOOTH_SMALL; COARSEST's sweeps: methods/multigrid.py's COARSEST_SWEEPS, a #define
uniform int u_from_zero;
uniform int u_run;             // MIXING_DOTS: cells along x an invocation sums
#define MIXING_TERMS 5         // dF0.dF0, dF0.dF1, dF1.dF1, dF0.f, dF1.f

bool inside_dims(ivec3 c, ivec3 dims) {
    return all(greaterThanEqual(c, ivec3(0))) && all(lessThan(c, dims));
}
ivec3 slot_offset(int s) { return ivec3(s / 9, (s / 3) % 3, s % 3) - 1; }
// the axes level k + 1 halved (semi-coarsening: methods/multigrid.py's coarsened_axes), where its dims differ
bvec3 coarsened() { return notEqual(u_level_dims, u_coarser_dims); }

// Trilinear prolongation along one axis: fine cell j takes 3/4 of its parent and 1/4 of the parent's neighbour on
// its side, all of its parent at the grid's faces; itself on an axis not coarsened (multigrid._prolongation_1d)
void parents(int j, int axis, out ivec2 p, out vec2 w) {
    if (!coarsened()[axis]) {
        p = ivec2(j, -1);
        w = vec2(1.0, 0.0);
        return;
    }
    int parent = j / 2, other = (j % 2 == 0) ? parent - 1 : parent + 1;
    if (other >= 0 && other < u_coarser_dims[axis]) {
        p = ivec2(parent, other);
        w = vec2(0.75, 0.25);
    } else {
        p = ivec2(parent, -1);
        w = vec2(1.0, 0.0);
    }
}

// P(j, J) along one axis for J = I - 1, I, I + 1: fine cell j's weights on coarse cell I's neighbours
vec3 coarse_weights(int j, int axis, int I) {
    ivec2 p;
    vec2 w;
    parents(j, axis, p, w);
    return w.x * vec3(equal(ivec3(p.x - I + 1), ivec3(0, 1, 2))) + w.y * vec3(equal(ivec3(p.y - I + 1), ivec3(0, 1, 2)));
}

#if PASS == PROLONG || PASS == PROLONG_FINE
// (P e)(j): level k + 1's x at fine cell j of level k
vec3 prolonged(ivec3 j) {
    ivec2 px, py, pz;
    vec2 wx, wy, wz;
    parents(j.x, 0, px, wx);
    parents(j.y, 1, py, wy);
    parents(j.z, 2, pz, wz);
    vec3 e = vec3(0.0);
    for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 2; ++b)
            for (int d = 0; d < 2; ++d) {
                float w = wx[a] * wy[b] * wz[d];
                if (w > 0.0) e += w * imageLoad(u_coarser_x, ivec3(px[a], py[b], pz[d])).rgb;
            }
    return e;
}
#endif

// R A P's row of coarse cell I: entry a = A(i, j) of a child i of I, spread over j's parents J with P(j, J), a
// tensor product: for each channel and z-offset the 3 x 3 (x, y) block outerProduct(P_x, P_y) (acc[3 channel + z],
// every index constant: a local array indexed by a computed slot is slow where the compiler spills it, as llvmpipe)
void spread(ivec3 I, ivec3 j, vec3 a, inout mat3 acc[9]) {
    vec3 px = coarse_weights(j.x, 0, I.x), py = coarse_weights(j.y, 1, I.y), pz = coarse_weights(j.z, 2, I.z);
    mat3 block = outerProduct(px, py);  // block[oy][ox] = P_x[ox] P_y[oy]
    for (int ch = 0; ch < 3; ++ch)
        for (int oz = 0; oz < 3; ++oz)
            acc[3 * ch + oz] += (a[ch] * pz[oz]) * block;
}

// R A P's row of coarse cell I from a child i's 7-point row (diag, and w toward each neighbour: A's entry is -w, 0
// beyond the grid): the row's x terms with the diagonal are one tensor product with P's y and z weights at i, and its
// y and z terms one each (3 instead of 7)
void spread7(ivec3 I, ivec3 i, vec3 diag, vec3 w[6], inout mat3 acc[9]) {
    ivec3 lo = max(i - 1, 0), hi = min(i + 1, u_level_dims - 1);  // a neighbour beyond the grid has w = 0
    vec3 px = coarse_weights(i.x, 0, I.x), py = coarse_weights(i.y, 1, I.y), pz = coarse_weights(i.z, 2, I.z);
    vec3 pxm = coarse_weights(lo.x, 0, I.x), pxp = coarse_weights(hi.x, 0, I.x);
    vec3 pym = coarse_weights(lo.y, 1, I.y), pyp = coarse_weights(hi.y, 1, I.y);
    vec3 pzm = coarse_weights(lo.z, 2, I.z), pzp = coarse_weights(hi.z, 2, I.z);
    mat3 bxy = outerProduct(px, py);
    for (int ch = 0; ch < 3; ++ch) {
        vec3 u = diag[ch] * px - w[0][ch] * pxm - w[1][ch] * pxp;
        vec3 v = -(w[2][ch] * pym + w[3][ch] * pyp);
        vec3 t = -(w[4][ch] * pzm + w[5][ch] * pzp);
        mat3 b = outerProduct(u, py) + outerProduct(px, v);
        for (int oz = 0; oz < 3; ++oz)
            acc[3 * ch + oz] += pz[oz] * b + t[oz] * bxy;
    }
}

// a level-k + 1 cell's children on level k: 2 per coarsened axis (1 at an odd axis's last cell), else itself
ivec3 first_child(ivec3 I) { return ivec3(mix(I, 2 * I, coarsened())); }
ivec3 child_count() { return ivec3(mix(ivec3(1), ivec3(2), coarsened())); }

#if PASS == SMOOTH || PASS == RESIDUAL_LEVEL || PASS == COARSEST || PASS == SMOOTH_SMALL
// (A x)(c) on level k: the 27 entries of its stencil (0 toward a neighbour beyond the grid, which is not read)
vec3 level_product(ivec3 c) {
    vec3 ax = vec3(0.0);
    for (int s = 0; s < 27; ++s) {
        ivec3 o = slot_offset(s), j = c + o;
        if (inside_dims(j, u_level_dims)) ax += imageLoad(u_level_stencil, 3 * c + o + 1).rgb * imageLoad(u_level_x, j).rgb;
    }
    return ax;
}

void gauss_seidel(ivec3 c) {
    vec3 x = imageLoad(u_level_x, c).rgb, diag = imageLoad(u_level_stencil, 3 * c + 1).rgb;
    imageStore(u_level_x, c, vec4(x + (imageLoad(u_level_b, c).rgb - level_product(c)) / diag, 0.0));
}

int colour_of(ivec3 c) { return ((c.x & 1) << 2) | ((c.y & 1) << 1) | (c.z & 1); }
ivec3 cell_of(int index, ivec3 dims) { return ivec3(index % dims.x, (index / dims.x) % dims.y, index / (dims.x * dims.y)); }
#endif

#if PASS == SAVE || PASS == MIXING_DOTS || PASS == MIX
// step i's x or f (part 0 or 1) at fine cell c
vec3 history(int i, int part, ivec3 c) {
    ivec3 at = c + ivec3(part * u_history_width, 0, 0);
    return (i == 0 ? imageLoad(u_history0, at) : (i == 1 ? imageLoad(u_history1, at) : imageLoad(u_history2, at))).rgb;
}
void store_history(int i, int part, ivec3 c, vec3 v) {
    ivec3 at = c + ivec3(part * u_history_width, 0, 0);
    if (i == 0) imageStore(u_history0, at, vec4(v, 0.0));
    else if (i == 1) imageStore(u_history1, at, vec4(v, 0.0));
    else imageStore(u_history2, at, vec4(v, 0.0));
}
#endif

#if PASS >= STENCIL_FINE
void multigrid_main() {
    ivec3 id = ivec3(gl_GlobalInvocationID);
#if PASS == STENCIL_FINE || PASS == STENCIL || PASS == RESTRICT_FINE || PASS == RESTRICT
    ivec3 I = id;
    if (!inside_dims(I, u_coarser_dims)) return;
#if PASS == RESTRICT_FINE || PASS == RESTRICT
    vec3 sum = vec3(0.0);
#else
    mat3 acc[9];
    for (int t = 0; t < 9; ++t) acc[t] = mat3(0.0);
#endif
    ivec3 n = child_count();
    for (int a = 0; a < n.x; ++a)
        for (int b = 0; b < n.y; ++b)
            for (int d = 0; d < n.z; ++d) {
                ivec3 i = first_child(I) + ivec3(a, b, d);
                if (!inside_dims(i, u_level_dims)) continue;
#if PASS == RESTRICT_FINE
                sum += imageLoad(u_residual, i).rgb;
#elif PASS == RESTRICT
                sum += imageLoad(u_level_r, i).rgb;
#elif PASS == STENCIL_FINE
                float sigma_t = imageLoad(u_medium, i).x;
                vec3 sigma_a = sigma_t - u_albedo * sigma_t;  // as the other passes round it
                vec3 diag, own, w[6], d_face[6];
                stencil7(i, sigma_a, diag, own, w, d_face);
                spread7(I, i, diag, w, acc);
#else
                for (int s = 0; s < 27; ++s) {
                    ivec3 o = slot_offset(s), j = i + o;
                    if (inside_dims(j, u_level_dims)) spread(I, j, imageLoad(u_level_stencil, 3 * i + o + 1).rgb, acc);
                }
#endif
            }
#if PASS == RESTRICT_FINE || PASS == RESTRICT
    imageStore(u_coarser_b, I, vec4(sum, 0.0));
#else
    for (int ox = 0; ox < 3; ++ox)
        for (int oy = 0; oy < 3; ++oy)
            for (int oz = 0; oz < 3; ++oz)
                imageStore(u_coarser_stencil, 3 * I + ivec3(ox, oy, oz),
                           vec4(acc[oz][oy][ox], acc[3 + oz][oy][ox], acc[6 + oz][oy][ox], 0.0));
#endif
#elif PASS == SMOOTH
    ivec3 c = 2 * id + ivec3((u_colour >> 2) & 1, (u_colour >> 1) & 1, u_colour & 1);
    if (inside_dims(c, u_level_dims)) gauss_seidel(c);
#elif PASS == RESIDUAL_LEVEL
    if (inside_dims(id, u_level_dims)) imageStore(u_level_r, id, vec4(imageLoad(u_level_b, id).rgb - level_product(id), 0.0));
#elif PASS == ZERO_LEVEL
    if (inside_dims(id, u_level_dims)) imageStore(u_level_x, id, vec4(0.0));
#elif PASS == PROLONG
    if (!inside_dims(id, u_level_dims)) return;
    imageStore(u_level_x, id, vec4(imageLoad(u_level_x, id).rgb + prolonged(id), 0.0));
#elif PASS == PROLONG_FINE
    if (!inside_dims(id, u_level_dims)) return;
    imageStore(u_fluence, id, vec4(max(phi_at(id) + prolonged(id), 0.0), 0.0));
#elif PASS == COARSEST
    // the coarsest level has at most 64 cells (methods/multigrid.py's COARSEST_CELLS): one invocation sweeps them
    // all, colour by colour (a barrier between colours costs more on llvmpipe than the whole level's arithmetic)
    if (id != ivec3(0)) return;
    int cells = u_level_dims.x * u_level_dims.y * u_level_dims.z;
    for (int index = 0; index < cells; ++index) imageStore(u_level_x, cell_of(index, u_level_dims), vec4(0.0));
    for (int sweep = 0; sweep < COARSEST_SWEEPS; ++sweep)
        for (int colour = 0; colour < 8; ++colour)
            for (int index = 0; index < cells; ++index) {
                ivec3 c = cell_of(index, u_level_dims);
                if (colour_of(c) == colour) gauss_seidel(c);
            }
#elif PASS == SMOOTH_SMALL
    // u_sweeps Gauss-Seidel sweeps of a small level in one workgroup (64 invocations, a barrier between colours:
    // one dispatch instead of 8 a sweep, whose overhead is most of a small level's time)
    int cells = u_level_dims.x * u_level_dims.y * u_level_dims.z;
    int lane = int(gl_LocalInvocationIndex);
    if (u_from_zero != 0)
        for (int index = lane; index < cells; index += 64) imageStore(u_level_x, cell_of(index, u_level_dims), vec4(0.0));
    memoryBarrierImage();
    barrier();
    for (int sweep = 0; sweep < u_sweeps; ++sweep)
        for (int colour = 0; colour < 8; ++colour) {
            for (int index = lane; index < cells; index += 64) {
                ivec3 c = cell_of(index, u_level_dims);
                if (colour_of(c) == colour) gauss_seidel(c);
            }
            memoryBarrierImage();
            barrier();
        }
#else  // SAVE, MIXING_DOTS, MIX: per fine cell
    bool live = inside_dims(id, u_level_dims);
#if PASS == SAVE
    if (live) store_history(u_m, 0, id, phi_at(id));
#elif PASS == MIXING_DOTS
    // one invocation sums u_run cells along x: a barrier-free reduction (on llvmpipe a workgroup's barrier and
    // shared sums took 14 times the pass's loads alone: docs/probes/gl_storage.py); each invocation's sums are read back and summed in float64
    vec3 terms[MIXING_TERMS];
    for (int t = 0; t < MIXING_TERMS; ++t) terms[t] = vec3(0.0);
    for (int r = 0; r < u_run; ++r) {
        ivec3 c = ivec3(u_run * id.x + r, id.y, id.z);
        if (!inside_dims(c, u_level_dims)) break;
        vec3 f = phi_at(c) - history(u_m, 0, c);
        store_history(u_m, 1, c, f);
        if (u_m >= 1) {
            vec3 df0 = (u_m == 1 ? f : history(1, 1, c)) - history(0, 1, c);
            terms[0] += df0 * df0;
            terms[3] += df0 * f;
            if (u_m == 2) {
                vec3 df1 = f - history(1, 1, c);
                terms[1] += df0 * df1;
                terms[2] += df1 * df1;
                terms[4] += df1 * f;
            }
        }
    }
    uvec3 n = gl_NumWorkGroups * gl_WorkGroupSize;
    uint invocation = gl_GlobalInvocationID.x + n.x * (gl_GlobalInvocationID.y + n.y * gl_GlobalInvocationID.z);
    for (int t = 0; t < MIXING_TERMS; ++t) u_partials[MIXING_TERMS * invocation + uint(t)] = vec4(terms[t], 0.0);
#else  // MIX
    if (!live) return;
    vec3 x0 = history(0, 0, id), f0 = history(0, 1, id);
    vec3 phi;
    if (u_m == 0) {
        phi = x0 + u_beta * f0;
    } else {
        vec3 x1 = history(1, 0, id), f1 = history(1, 1, id);
        if (u_m == 1) {
            phi = x1 + u_beta * f1 - u_gamma0 * ((x1 - x0) + u_beta * (f1 - f0));
        } else {
            vec3 x2 = history(2, 0, id), f2 = history(2, 1, id);
            phi = x2 + u_beta * f2 - u_gamma0 * ((x1 - x0) + u_beta * (f1 - f0))
                  - u_gamma1 * ((x2 - x1) + u_beta * (f2 - f1));
        }
    }
    imageStore(u_fluence, id, vec4(max(phi, 0.0), 0.0));
#endif
#endif
}
#endif

void main() {
#if PASS >= STENCIL_FINE
    multigrid_main();
#else
#if PASS == SWEEP
    // one invocation per cell of this colour: x runs over every other cell, starting where (x + y + z) has
    // the colour's parity (half the invocations of a dispatch over the whole grid)
    ivec3 c = ivec3(gl_GlobalInvocationID);
    c.x = 2 * c.x + ((c.y + c.z + u_colour) & 1);
#else
    ivec3 c = ivec3(gl_GlobalInvocationID);
#endif
    if (!inside(c)) return;
#if PASS == MEDIUM
    // sigma_t: the mean of the cell's voxels; the source: the mean of density x T_sun over them, a march from
    // each non-empty voxel's centre (a cell about one optical depth thick does not see one transmittance)
    ivec3 res = textureSize(u_volume, 0);
    int k = u_cell_voxels;
    float density = 0.0, lit = 0.0;
    for (int i = 0; i < k; ++i)
        for (int j = 0; j < k; ++j)
            for (int l = 0; l < k; ++l) {
                ivec3 v = u_voxel_lo + c * k + ivec3(i, j, l);
                if (any(lessThan(v, ivec3(0))) || any(greaterThanEqual(v, res))) continue;
                float rho = texelFetch(u_volume, v, 0).r;
                if (rho <= 0.0) continue;
                density += rho;
                vec3 x = u_box_min + (vec3(v) + 0.5) / vec3(res) * u_box_size;
                int steps = u_sun_steps;  // 0: steps of at most u_sun_step_length (methods/diffusion.py's march_steps)
                if (steps == 0) {
                    float path = max(box_hits_between(x, u_sun, u_occupied_lo, u_occupied_hi).y, 0.0);
                    steps = max(int(ceil(path / u_sun_step_length - 1e-3)), 1);
                }
                lit += rho * sun_march(x, steps, 0.0).x;
            }
    float n = float(k * k * k);
    imageStore(u_medium, c, vec4(u_extinction * density / n, u_albedo * u_extinction * lit / n * u_irradiance));
#else
    vec4 m = imageLoad(u_medium, c);
    vec3 sigma_s = u_albedo * m.x;
    vec3 sigma_a = m.x - sigma_s;
#if PASS == COEFFICIENT
    vec3 sigma_tr = sigma_a + sigma_s * (1.0 - u_mean_cosine);
    vec3 d;
    if (u_free_streaming == 0.0) {
        d = 1.0 / (3.0 * max(sigma_tr, vec3(u_sigma_floor)));
    } else {
        vec3 phi = phi_at(c);
        vec3 grad2 = vec3(0.0);
        for (int axis = 0; axis < 3; ++axis) {
            vec3 g = phi_gradient(c, axis);
            grad2 += g * g;
        }
        // |grad phi| / phi; R = q / sigma_tr; phi + PHI_FLOOR x the neighbourhood's largest (methods/diffusion.py)
        vec3 q = sqrt(grad2) / max(phi + PHI_FLOOR * phi_neighbourhood_max(c), vec3(1e-30));
        for (int ch = 0; ch < 3; ++ch) {
            if (sigma_tr[ch] > 0.0)
                d[ch] = lambda_lp(u_free_streaming * q[ch] / sigma_tr[ch]) / sigma_tr[ch];
            else
                d[ch] = q[ch] > 0.0 ? 1.0 / (u_free_streaming * q[ch]) : u_d_max;
        }
    }
    imageStore(u_coefficient_lagged, c, imageLoad(u_coefficient, c));
    imageStore(u_coefficient, c, vec4(min(d, vec3(u_d_max)), 0.0));
#elif PASS == DAMP
    // the product of two D's can underflow where the fluence is held at 0 (D about 1e-30 there): each root first
    imageStore(u_coefficient, c, vec4(sqrt(imageLoad(u_coefficient_lagged, c).rgb) * sqrt(d_at(c)), 0.0));
#elif PASS == FLUX
    vec3 d = d_at(c), s0 = m.yzw;
    vec3 f[3];
    for (int axis = 0; axis < 3; ++axis)
        f[axis] = -d * phi_gradient(c, axis) + 3.0 * d * u_mean_cosine * s0 * -u_sun[axis];
    imageStore(u_flux_x, c, vec4(f[0], 0.0));
    imageStore(u_flux_y, c, vec4(f[1], 0.0));
    imageStore(u_flux_z, c, vec4(f[2], 0.0));
#else
    vec3 diag, off, rhs, a_phi;
    row(c, sigma_a, m.yzw, diag, off, rhs, a_phi);
#if PASS == SWEEP
    vec3 phi = phi_at(c);
    // projected onto phi >= 0: without S1 the solution is non-negative (A is an M-matrix, the source is), an
    // overshoot is not; with S1 a negative fluence has no meaning, where the P1 closure would give one
    imageStore(u_fluence, c, vec4(max((1.0 - u_omega) * phi + u_omega * (rhs + off) / diag, 0.0), 0.0));
#else
    imageStore(u_residual, c, vec4(rhs - a_phi, 0.0));
#endif
#endif
#endif
#endif
}

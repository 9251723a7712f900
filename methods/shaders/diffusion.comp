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
// With an anisotropic phase function the first-collision source has a first moment S1 = g S0 l (l the direction
// the sun's light travels): the right-hand side is S0 - div(3 D S1), face values of S1 the mean of two cells'.
layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;
layout(rgba32f, binding = 0) uniform image3D u_medium;       // (sigma_t, source rgb)
layout(rgba32f, binding = 1) uniform image3D u_fluence;      // phi rgb
layout(rgba32f, binding = 2) uniform image3D u_coefficient;  // D rgb
layout(rgba32f, binding = 3) uniform writeonly image3D u_residual;
layout(rgba32f, binding = 4) uniform writeonly image3D u_flux_x;  // F . e_x per channel (FLUX)
layout(rgba32f, binding = 5) uniform writeonly image3D u_flux_y;
layout(rgba32f, binding = 6) uniform writeonly image3D u_flux_z;
layout(rgba32f, binding = 7) uniform image3D u_coefficient_lagged;  // the D of the last sweeps (DAMP)
uniform ivec3 u_grid_dims;
uniform ivec3 u_voxel_lo;       // voxel index of cell 0's first voxel (negative in the padding)
uniform int u_cell_voxels;      // k
uniform vec3 u_grid_lo;         // world position of the grid's low corner
uniform vec3 u_cell;            // world size of a cell per axis
uniform int u_sun_steps;
uniform float u_free_streaming;  // c: the limiter's flux tends to phi / c (sqrt 3 Milne, 2 Marshak, 1 Levermore-Pomraning);
                                 // 0 = classical D = 1 / (3 max(sigma_tr, u_sigma_floor))
uniform float u_sigma_floor;
uniform float u_d_max;          // cap on D where neither medium nor gradient bounds it
uniform float u_mean_cosine;    // g of the phase function (0 isotropic): sigma_tr = sigma_a + sigma_s (1 - g)
uniform int u_colour;
uniform float u_omega;

#define MEDIUM 0
#define COEFFICIENT 1
#define SWEEP 2
#define RESIDUAL 3
#define FLUX 4
#define DAMP 5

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

// (coth x - 1/x) / x: lambda of Levermore-Pomraning at x; a series below 0.5, where the closed form cancels
float lambda_lp(float x) {
    if (x < 0.5) {
        float x2 = x * x;
        return 1.0 / 3.0 + x2 * (-1.0 / 45.0 + x2 * (2.0 / 945.0 + x2 * (-1.0 / 4725.0 + x2 * 2.0 / 93555.0)));
    }
    return (1.0 / tanh(min(x, 40.0)) - 1.0 / x) / x;
}

// The cell's row of A phi = b, per channel: the diagonal (harmonic-mean face D / h^2 to each neighbour,
// Marshak's 2 D / (h (4 D + h)) at the grid's outer faces, sigma_a), the off-diagonal sum over the neighbours'
// phi, and b = S0 - div(3 D S1) (the divergence only with an anisotropic phase; vacuum beyond the grid).
void row(ivec3 c, vec3 sigma_a, vec3 s0, out vec3 diag, out vec3 off, out vec3 rhs) {
    vec3 dc = d_at(c);
    vec3 beam = -u_sun * u_mean_cosine;  // S1 / S0 = g l
    diag = sigma_a;
    off = vec3(0.0);
    rhs = s0;
    for (int axis = 0; axis < 3; ++axis) {
        float h = u_cell[axis];
        for (int side = -1; side <= 1; side += 2) {
            ivec3 n = c;
            n[axis] += side;
            vec3 d_face = dc, s0_n = vec3(0.0);
            if (inside(n)) {
                vec3 dn = d_at(n);
                d_face = 2.0 * dc * dn / max(dc + dn, vec3(1e-30));
                vec3 w = d_face / (h * h);
                diag += w;
                off += w * phi_at(n);
                s0_n = imageLoad(u_medium, n).yzw;
            } else {
                diag += 2.0 * dc / (h * (4.0 * dc + h));
            }
            if (u_mean_cosine != 0.0)
                rhs -= float(side) * 3.0 * d_face * 0.5 * (s0 + s0_n) * beam[axis] / h;
        }
    }
}

void main() {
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
                lit += rho * sun_march(u_box_min + (vec3(v) + 0.5) / vec3(res) * u_box_size, u_sun_steps, 0.0).x;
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
        vec3 q = sqrt(grad2) / max(phi, vec3(1e-30));  // |grad phi| / phi; R = q / sigma_tr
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
    vec3 diag, off, rhs;
    row(c, sigma_a, m.yzw, diag, off, rhs);
#if PASS == SWEEP
    vec3 phi = phi_at(c);
    // projected onto phi >= 0: without S1 the solution is non-negative (A is an M-matrix, the source is), an
    // overshoot is not; with S1 a negative fluence has no meaning, where the P1 closure would give one
    imageStore(u_fluence, c, vec4(max((1.0 - u_omega) * phi + u_omega * (rhs + off) / diag, 0.0), 0.0));
#else
    imageStore(u_residual, c, vec4(rhs - (diag * phi_at(c) - off), 0.0));
#endif
#endif
#endif
}

// Temporal amortisation's resolve (docs/design.md §9): each frame after a sequence's first marches one pixel of
// each u_block x u_block block (u_offset within it, in a fixed order over the frames) into u_fresh, at block
// coordinates; every other pixel takes the previous frame's resolved image, reprojected with the camera's motion
// to where the cloud's front (the first occupied coarse cell along the pixel's ray) was seen, and, where the scene
// changed, clamped to the range of the fresh pixels around it (a neighbourhood clamp, as TAA's). Where the
// reprojection leaves the previous image, the history is rejected and the fresh pixels are interpolated.
// Needs the occupancy grid (SKIP's uniforms and empty_run, common.glsl).
uniform sampler2D u_fresh;        // this frame's marched pixels (radiance, T), one per block
uniform sampler2D u_history;      // the previous frame's resolved image, float, LINEAR
uniform ivec2 u_fresh_dims;       // blocks per axis
uniform int u_block;
uniform ivec2 u_offset;
uniform vec2 u_resolution;
uniform vec3 u_cam_forward;
uniform vec3 u_cam_right;
uniform vec3 u_cam_up;
uniform vec2 u_screen_scale;
uniform vec3 u_eye;
uniform vec3 u_prev_eye;          // the previous frame's camera
uniform vec3 u_prev_forward;
uniform vec3 u_prev_right;
uniform vec3 u_prev_up;
uniform vec2 u_prev_screen_scale;
uniform bool u_camera_moved;      // false: the history's pixels are these very pixels
uniform bool u_clamp;             // the scene changed since the history: clamp it to the fresh neighbourhood
out vec4 out_color;

vec4 fresh(ivec2 b) {
    return TEXEL2D(u_fresh, clamp(b, ivec2(0), u_fresh_dims - 1));
}

// The depth the history is reprojected at: halfway between where the ray enters its first occupied coarse cell
// and leaves its last (the grid walked cell by cell through the occupied box). A cloud's radiance comes from inside
// it, not from a surface; on cumulus the front cell's depth reprojected worse than no reprojection at all. A ray
// that meets no occupied cell takes the depth of the occupied box's centre (it sees no cloud: radiance 0 and T 1
// whatever depth it is reprojected at, up to the cloud's edges).
float cloud_depth(vec3 o, vec3 w) {
    float centre = max(dot(0.5 * (u_occupied_lo + u_occupied_hi) - o, w), 0.0);
    vec2 hit = box_hits_between(o, w, u_occupied_lo, u_occupied_hi);
    if (hit.y <= hit.x) return centre;
    int cells = u_occupancy_dims.x + u_occupancy_dims.y + u_occupancy_dims.z + 3;
    float t = hit.x, front = -1.0, back = -1.0;
    bool occupied;
    for (int i = 0; i < cells && t < hit.y; ++i) {
        float e = segment_end(o, w, t, hit.y, occupied);
        if (occupied) {
            front = front < 0.0 ? t : front;
            back = e;
        }
        t = e;
    }
    return front < 0.0 ? centre : 0.5 * (front + back);
}

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 b = p / u_block;
    if (p - b * u_block == u_offset) {  // marched this frame
        out_color = fresh(b);
        return;
    }
    // the four fresh pixels around p: their bilinear interpolation (the fallback) and their range (the clamp)
    vec2 f = (vec2(p) - vec2(u_offset)) / float(u_block);
    ivec2 b0 = ivec2(floor(f));
    vec2 t = f - vec2(b0);
    vec4 s00 = fresh(b0), s10 = fresh(b0 + ivec2(1, 0)), s01 = fresh(b0 + ivec2(0, 1)), s11 = fresh(b0 + ivec2(1, 1));
    vec4 interpolated = mix(mix(s00, s10, t.x), mix(s01, s11, t.x), t.y);
    vec4 history;
    if (!u_camera_moved) {
        history = TEXEL2D(u_history, p);
    } else {
        vec2 ndc = (vec2(p) + 0.5) / u_resolution * 2.0 - 1.0;
        vec3 w = normalize(u_cam_forward + ndc.x * u_screen_scale.x * u_cam_right + ndc.y * u_screen_scale.y * u_cam_up);
        vec3 q = u_eye + cloud_depth(u_eye, w) * w - u_prev_eye;
        float z = dot(q, u_prev_forward);
        vec2 uv = 0.5 + 0.5 * vec2(dot(q, u_prev_right) / (z * u_prev_screen_scale.x),
                                   dot(q, u_prev_up) / (z * u_prev_screen_scale.y));
        if (z <= 0.0 || any(lessThan(uv, vec2(0.0))) || any(greaterThan(uv, vec2(1.0)))) {
            out_color = interpolated;  // the history never saw this point: rejected
            return;
        }
        history = FETCH2D(u_history, uv);
    }
    if (u_clamp) {  // the range of the 4 x 4 fresh pixels around p (the 2 x 2 above and their ring)
        vec4 lo = vec4(1e30), hi = vec4(-1e30);
        for (int j = -1; j <= 2; ++j)
            for (int i = -1; i <= 2; ++i) {
                vec4 v = fresh(b0 + ivec2(i, j));
                lo = min(lo, v);
                hi = max(hi, v);
            }
        history = clamp(history, lo, hi);
    }
    out_color = history;
}

// Slice polygons made on the GPU, projected by either the camera or the light. Vertex k of slice i is the
// k-th, in angle order around the polygon, of the points where the plane n . x = s_i crosses the 12 edges of
// the slice box, so a frame uploads nothing and runs no per-slice geometry on the CPU (the idea of Rezk-Salama
// & Kolb 2005, "A vertex program for efficient box-plane intersection"; Engel et al., Real-Time Volume
// Graphics, §3.5). Drawn as a TRIANGLE_FAN of 6 vertices (a plane meets a box in at most a hexagon): a polygon
// of fewer vertices repeats its last, which adds triangles of no area. The same rule as
// methods/slicing.py's clip_plane_to_box, the reference tests/test_slice_geometry.py compares this with.
in vec2 in_slice;  // (slice index i, polygon vertex k in 0..5), a static buffer made once at set-up
uniform vec3 u_slice_normal;  // n, unit
uniform float u_slice_s_min;  // slice i is the plane n . x = s_min + (i + 1/2) spacing
uniform float u_slice_spacing;
uniform vec3 u_slice_lo;  // the slice box (the occupied part of the volume), world units
uniform vec3 u_slice_hi;
uniform mat4 u_clip_from_world;
#if BRICKS
// clip = bricks: each instance clips the plane to one brick (an occupied coarse cell within the slice box, see
// methods/slicing.py Bricks) instead of the slice box; brick j's corners are texels 2 j (lo) and 2 j + 1 (hi) of
// u_bricks, a row of BRICK_TEXTURE_WIDTH texels after another, and this slice's run starts at u_brick_first
uniform sampler2D u_bricks;
uniform int u_brick_first;
#endif
out vec3 v_world;

// corner c has coordinates (c & 1, c >> 1 & 1, c >> 2 & 1) between lo and hi; the edges join corners one bit apart
const ivec2 EDGES[12] = ivec2[12](ivec2(0, 1), ivec2(0, 2), ivec2(0, 4), ivec2(1, 3), ivec2(1, 5), ivec2(2, 3),
                                  ivec2(2, 6), ivec2(3, 7), ivec2(4, 5), ivec2(4, 6), ivec2(5, 7), ivec2(6, 7));

vec3 box_lo, box_hi;

// the corners select lo or hi per axis (no arithmetic), so bricks that share a face share its corners exactly
vec3 corner(int c) {
    return vec3((c & 1) != 0 ? box_hi.x : box_lo.x, ((c >> 1) & 1) != 0 ? box_hi.y : box_lo.y,
                ((c >> 2) & 1) != 0 ? box_hi.z : box_lo.z);
}

// A corner's height above plane s, and a crossing of an edge, each in one fixed order of operations (precise: not
// fused or reordered), so a corner or an edge that two bricks share gives both the same bits wherever the compiler
// put the computation in the unrolled loop: their polygons then share the crossing points exactly.
float height(vec3 c, float s) {
    precise float h = c.x * u_slice_normal.x;
    h += c.y * u_slice_normal.y;
    h += c.z * u_slice_normal.z;
    h -= s;
    return h;
}

vec3 crossing(vec3 a, vec3 b, float ha, float hb) {
    precise float t = ha / (ha - hb);
    precise vec3 p = a + t * (b - a);
    return p;
}

void main() {
#if BRICKS
    int j = 2 * (u_brick_first + gl_InstanceID), width = textureSize(u_bricks, 0).x;
    box_lo = texelFetch(u_bricks, ivec2(j % width, j / width), 0).xyz;
    box_hi = texelFetch(u_bricks, ivec2((j + 1) % width, (j + 1) / width), 0).xyz;
#else
    box_lo = u_slice_lo;
    box_hi = u_slice_hi;
#endif
    float s = u_slice_s_min + (in_slice.x + 0.5) * u_slice_spacing;
    vec3 points[6];
    int n = 0;
    for (int e = 0; e < 12; ++e) {
        vec3 a = corner(EDGES[e].x), b = corner(EDGES[e].y);
        float ha = height(a, s), hb = height(b, s);
        if ((ha < 0.0) != (hb < 0.0) && n < 6) {  // a corner on the plane counts on its side >= 0, as in slicing.py
            points[n] = crossing(a, b, ha, hb);
            n += 1;
        }
    }
    vec3 world = box_lo;  // fewer than 3 crossings: every vertex at one point, nothing is drawn
    if (n >= 3) {
        vec3 centre = vec3(0.0);
        for (int j = 0; j < n; ++j) centre += points[j];
        centre /= float(n);
        vec3 u = normalize(points[0] - centre);
        vec3 w = cross(u_slice_normal, u);
        float angle[6];
        for (int j = 0; j < n; ++j) angle[j] = atan(dot(points[j] - centre, w), dot(points[j] - centre, u));
        int k = min(int(in_slice.y + 0.5), n - 1);
        world = points[0];
        for (int j = 0; j < n; ++j) {  // the point of rank k in angle order (ties by edge order)
            int rank = 0;
            for (int m = 0; m < n; ++m) rank += int(angle[m] < angle[j] || (angle[m] == angle[j] && m < j));
            if (rank == k) world = points[j];
        }
    }
    v_world = world;
    gl_Position = u_clip_from_world * vec4(world, 1.0);
}

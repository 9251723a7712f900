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
out vec3 v_world;

// corner c has coordinates (c & 1, c >> 1 & 1, c >> 2 & 1) between lo and hi; the edges join corners one bit apart
const ivec2 EDGES[12] = ivec2[12](ivec2(0, 1), ivec2(0, 2), ivec2(0, 4), ivec2(1, 3), ivec2(1, 5), ivec2(2, 3),
                                  ivec2(2, 6), ivec2(3, 7), ivec2(4, 5), ivec2(4, 6), ivec2(5, 7), ivec2(6, 7));

vec3 corner(int c) {
    return mix(u_slice_lo, u_slice_hi, vec3(float(c & 1), float((c >> 1) & 1), float((c >> 2) & 1)));
}

void main() {
    float s = u_slice_s_min + (in_slice.x + 0.5) * u_slice_spacing;
    vec3 points[6];
    int n = 0;
    for (int e = 0; e < 12; ++e) {
        vec3 a = corner(EDGES[e].x), b = corner(EDGES[e].y);
        float ha = dot(a, u_slice_normal) - s, hb = dot(b, u_slice_normal) - s;
        if ((ha < 0.0) != (hb < 0.0) && n < 6) {  // a corner on the plane counts on its side >= 0, as in slicing.py
            points[n] = a + ha / (ha - hb) * (b - a);
            n += 1;
        }
    }
    vec3 world = u_slice_lo;  // fewer than 3 crossings: every vertex at one point, nothing is drawn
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

"""Slice geometry, in one place, for every slice method (docs/design.md §3).

Notation: `v` points from the scene toward the eye (minus the camera's forward axis), `l` toward the
sun, `d_l = -l` is the way light travels. The eye axis `e` is oriented so that e . d_l >= 0: e = v in
case (a) (v . l <= 0, sun behind the cloud, back-to-front compositing) and e = -v in case (b)
(v . l > 0, sun behind the viewer, front-to-back). The slice normal is n = slerp(e, d_l, r); slices
are planes perpendicular to n, clipped to the volume box, spaced d = extent_n / N, and processed in
increasing n . x, which is the order light travels because n . d_l >= 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The 12 box edges as pairs of corner indices; corner k has coordinates (k & 1, k >> 1 & 1, k >> 2 & 1).
_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1]


def box_corners(box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    k = np.arange(8)
    bits = np.stack([k & 1, (k >> 1) & 1, (k >> 2) & 1], axis=1)
    return np.where(bits == 1, box_max, box_min).astype(np.float64)


def slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Unit vector a fraction t of the way from unit a to unit b along the great circle."""
    cos_ab = float(np.clip(np.dot(a, b), -1.0, 1.0))
    theta = math.acos(cos_ab)
    if theta < 1e-9:
        return a.copy()
    out = (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / math.sin(theta)
    return out / np.linalg.norm(out)


@dataclass(frozen=True)
class SliceAxes:
    """The orientation of one slicing: normal, case, and the angles the paper names."""

    normal: np.ndarray  # n, unit
    case: str  # "a" (v . l <= 0, back to front), "b" (v . l > 0, front to back), or "view" (no sun)
    eye_axis: np.ndarray  # e
    theta: float  # angle(e, d_l), radians
    theta_e: float  # angle(n, e)
    theta_s: float  # angle(n, d_l)

    @property
    def back_to_front(self) -> bool:
        return self.case != "b"


def slice_axes(view: np.ndarray, sun: np.ndarray | None, ratio: float) -> SliceAxes:
    """Slice orientation for eye axis `view` (= v) and sun direction `sun` (= l, or None)."""
    v = view / np.linalg.norm(view)
    if sun is None:  # nothing to attenuate toward: plain view-aligned slices, back to front
        return SliceAxes(v, "view", v, 0.0, 0.0, 0.0)
    l = sun / np.linalg.norm(sun)
    d_l = -l
    case = "a" if np.dot(v, l) <= 0.0 else "b"
    e = v if case == "a" else -v
    n = slerp(e, d_l, ratio)
    angle = lambda x, y: math.acos(float(np.clip(np.dot(x, y), -1.0, 1.0)))  # noqa: E731
    return SliceAxes(n, case, e, angle(e, d_l), angle(n, e), angle(n, d_l))


# A plane meets a box in at most a hexagon: the vertices a slice is drawn with (shaders/slice.vert).
SLICE_POLYGON_VERTICES = 6


def slice_vertex_index(count: int) -> np.ndarray:
    """(count, 6, 2) float32: (slice i, polygon vertex k) for every vertex slice.vert makes, the static buffer
    the slices are drawn from (slice i is vertices 6 i .. 6 i + 5)."""
    i, k = np.meshgrid(np.arange(count), np.arange(SLICE_POLYGON_VERTICES), indexing="ij")
    return np.stack([i, k], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class SlicePlan:
    """N planes perpendicular to `normal` across the box [lo, hi], at s_i = s_min + (i + 1/2) d, i = 0 (first
    processed) .. N-1; slice i stands for the interval [s_min + i d, s_min + (i + 1) d]. What a frame needs: the
    polygons themselves are made on the GPU (shaders/slice.vert), `slice_stack` makes them on the CPU."""

    normal: np.ndarray
    s_min: float
    spacing: float  # d, world units along the normal
    n: int
    lo: np.ndarray
    hi: np.ndarray

    def plane(self, i: int) -> float:
        return self.s_min + (i + 0.5) * self.spacing


def slice_plan(normal: np.ndarray, count: int, box_min: np.ndarray, box_max: np.ndarray) -> SlicePlan:
    proj = box_corners(box_min, box_max) @ normal
    s_min, s_max = float(proj.min()), float(proj.max())
    return SlicePlan(np.asarray(normal, np.float64), s_min, (s_max - s_min) / count, count,
                     np.asarray(box_min, np.float64), np.asarray(box_max, np.float64))


# Slices clipped to the occupied bricks (clip = bricks, docs/design.md §3.9): texels per row of the brick texture
# (two a brick: its lo and hi corners), within every GL's minimum of GL_MAX_TEXTURE_SIZE (1024)
BRICK_TEXTURE_WIDTH = 1024


@dataclass(frozen=True)
class Bricks:
    """The occupied coarse cells of the density grid, each clipped to the slice box: the only places a slice can
    meet medium (outside them every sample reads density 0, so a fragment there writes the blend's identity).
    lo, hi: (M, 3) float32 world corners, taken from one lattice of cell faces per axis, so bricks that share a
    face share its corners bit for bit; a plane's crossing of a shared edge is then the same point in both, and
    the rasteriser's rule for shared edges draws a pixel on a seam once (no seam blended twice, none open)."""

    lo: np.ndarray
    hi: np.ndarray
    cells: int  # coarse cells of the grid, occupied or not

    @property
    def empty_fraction(self) -> float:
        return 1.0 - len(self.lo) / self.cells if self.cells else 0.0


def bricks(occupancy: np.ndarray, box_min: np.ndarray, box_max: np.ndarray, cell: int, resolution,
           slice_lo: np.ndarray, slice_hi: np.ndarray) -> Bricks:
    """The bricks of `occupancy` (Scene.occupancy(cell): per coarse cell the largest density a sample in it can
    read) over the scene box [box_min, box_max] of `resolution` voxels, clipped to the slice box."""
    size = (np.asarray(box_max, np.float64) - np.asarray(box_min, np.float64)) / np.asarray(resolution, np.float64)
    faces = []
    for a in range(3):  # cell faces of axis a, clipped to the slice box: one float32 lattice
        k = np.arange(occupancy.shape[a] + 1)
        # a face at or past the grid's end is the box face itself (box_min + N h can round below it, which would
        # leave the slice box's rim uncovered where the medium reaches it)
        at = np.where(k * cell >= resolution[a], box_max[a], box_min[a] + k * cell * size[a])
        faces.append(np.clip(at, slice_lo[a], slice_hi[a]).astype(np.float32))
    idx = np.argwhere(occupancy > 0)
    lo = np.stack([faces[a][idx[:, a]] for a in range(3)], axis=1)
    hi = np.stack([faces[a][idx[:, a] + 1] for a in range(3)], axis=1)
    keep = np.all(hi > lo, axis=1)  # a cell outside the slice box clips to nothing
    return Bricks(lo[keep], hi[keep], int(occupancy.size))


@dataclass(frozen=True)
class BrickOrder:
    """The bricks sorted along one plan's normal, and per slice the run of them its plane can cross: slice i draws
    bricks first[i] .. first[i] + count[i] - 1 of `texels` (an instanced draw; a brick the plane misses makes an
    empty polygon). texels: (rows, BRICK_TEXTURE_WIDTH, 4) float32, brick j's lo at texel 2 j and hi at 2 j + 1."""

    texels: np.ndarray
    first: np.ndarray
    count: np.ndarray


def brick_order(bricks: Bricks, plan: SlicePlan) -> BrickOrder:
    """Brick j spans [smin_j, smax_j] along the normal, at most w wide, so the bricks a plane s crosses have
    smin in (s - w, s): one contiguous run once sorted by smin. Widened by a float32 rounding of the planes (the
    GPU places them in float32), which only adds bricks the plane misses."""
    n = np.asarray(plan.normal, np.float64)
    lo, hi = bricks.lo.astype(np.float64), bricks.hi.astype(np.float64)
    smin = np.minimum(lo * n, hi * n).sum(axis=1)
    smax = np.maximum(lo * n, hi * n).sum(axis=1)
    width = float((smax - smin).max(initial=0.0))
    order = np.argsort(smin, kind="stable")
    smin = smin[order]
    planes = plan.s_min + (np.arange(plan.n) + 0.5) * plan.spacing
    margin = 1e-5 * (float(np.abs(planes).max(initial=0.0)) + width + abs(plan.spacing))
    first = np.searchsorted(smin, planes - width - margin, side="left")
    count = np.searchsorted(smin, planes + margin, side="right") - first
    corners = np.zeros((2 * len(order), 4), np.float32)
    corners[0::2, :3], corners[1::2, :3] = bricks.lo[order], bricks.hi[order]
    rows = max(1, -(-len(corners) // BRICK_TEXTURE_WIDTH))
    texels = np.zeros((rows * BRICK_TEXTURE_WIDTH, 4), np.float32)
    texels[:len(corners)] = corners
    return BrickOrder(texels.reshape(rows, BRICK_TEXTURE_WIDTH, 4), first.astype(np.int64), count.astype(np.int64))


@dataclass(frozen=True)
class SliceStack:
    """N planes perpendicular to `normal`, at s_i = s_min + (i + 1/2) d, i = 0 (first processed) .. N-1;
    slice i stands for the interval [s_min + i d, s_min + (i + 1) d]. Their box-clipped polygons are
    triangulated into one vertex array: slice i is vertices[first[i] : first[i] + count[i]]."""

    normal: np.ndarray
    s_min: float
    spacing: float  # d, world units along the normal
    vertices: np.ndarray  # (M, 3) float32 world positions, triangles
    first: np.ndarray  # (N,) int
    count: np.ndarray  # (N,) int

    @property
    def n(self) -> int:
        return len(self.first)

    def plane(self, i: int) -> float:
        return self.s_min + (i + 0.5) * self.spacing


def clip_plane_to_box(normal: np.ndarray, s: float, corners: np.ndarray) -> np.ndarray:
    """The convex polygon {x in box : n . x = s}, vertices in order around it, (k, 3), k = 0 or 3..6."""
    h = corners @ normal - s
    points = []
    for a, b in _EDGES:
        if (h[a] < 0) != (h[b] < 0):
            t = h[a] / (h[a] - h[b])
            points.append(corners[a] + t * (corners[b] - corners[a]))
    if len(points) < 3:
        return np.zeros((0, 3))
    pts = np.array(points)
    centre = pts.mean(axis=0)
    u = pts[0] - centre
    if np.linalg.norm(u) < 1e-15:
        return np.zeros((0, 3))
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    order = np.argsort(np.arctan2((pts - centre) @ w, (pts - centre) @ u))
    return pts[order]


def slice_stack(normal: np.ndarray, count: int, box_min: np.ndarray, box_max: np.ndarray) -> SliceStack:
    """The plan's polygons made on the CPU, triangulated: the reference the GPU's (shaders/slice.vert) are
    tested against; no frame uses it."""
    corners = box_corners(box_min, box_max)
    plan = slice_plan(normal, count, box_min, box_max)
    s_min, spacing = plan.s_min, plan.spacing
    tris, first, counts = [], [], []
    total = 0
    for i in range(count):
        poly = clip_plane_to_box(normal, s_min + (i + 0.5) * spacing, corners)
        fan = [np.stack([poly[0], poly[k], poly[k + 1]]) for k in range(1, len(poly) - 1)]
        first.append(total)
        counts.append(3 * len(fan))
        total += 3 * len(fan)
        tris.extend(fan)
    vertices = np.concatenate(tris).astype(np.float32) if tris else np.zeros((0, 3), np.float32)
    return SliceStack(normal, s_min, spacing, vertices, np.array(first), np.array(counts))


def light_interval(stack: SlicePlan | SliceStack, axes: SliceAxes) -> float:
    """Distance light travels between consecutive slices: d / cos(theta_s)."""
    return stack.spacing / max(math.cos(axes.theta_s), 1e-6)


# The least |cos(w, n)| a pixel's ray may have: at 0 the ray runs inside a slice and its eye interval
# d / |cos| is unbounded. sin(10 degrees) keeps it under 5.8 d. Measured (homogeneous box, fov 120, sun 85
# degrees from the view, half_angle, 64x64): relative L2 over the 6.7% of box pixels the requested ratio
# composites in reverse is 1.83 unbent; bent to a 2 / 5 / 10 / 20 degree margin it is 0.58 / 0.34 / 0.25 /
# 0.11 at 200 slices and 0.23 / 0.092 / 0.064 / 0.032 at 800 (ratio used 0.40 / 0.36 / 0.28 / 0.11).
ORDER_MARGIN = math.sin(math.radians(10.0))


def order_margins(axes: SliceAxes, directions: np.ndarray) -> np.ndarray:
    """How well each pixel ray w keeps the compositing order: slices are processed in increasing n . x,
    which runs back to front along w when n . w < 0 (case (a), view-aligned) and front to back when n . w > 0
    (case (b)). Positive: in order; <= 0: that pixel would composite its slices in reverse."""
    sign = -1.0 if axes.back_to_front else 1.0
    return sign * (directions @ axes.normal)


@dataclass(frozen=True)
class OrderedAxes:
    """The slicing a frame uses, and how the requested one would have done: `violation_fraction` of the
    pixels that see the box would have been composited out of order at `ratio_requested`."""

    axes: SliceAxes
    ratio_requested: float
    ratio_used: float
    violation_fraction: float


def ordered_slice_axes(view: np.ndarray, sun: np.ndarray | None, ratio: float, directions: np.ndarray,
                       margin: float = ORDER_MARGIN) -> OrderedAxes:
    """`slice_axes` with the normal bent toward the eye axis (the ratio lowered, by bisection) just far enough
    that every pixel ray in `directions` (those that see the box) keeps the compositing order with
    |cos(w, n)| >= margin. At r = 0 the normal is the eye axis itself, in order for every pixel of a view
    narrower than 180 degrees, so the search always ends."""
    wanted = slice_axes(view, sun, ratio)
    if len(directions) == 0:
        return OrderedAxes(wanted, ratio, ratio, 0.0)
    margins = order_margins(wanted, directions)
    violation = float(np.mean(margins <= 0.0))
    if margins.min() >= margin:
        return OrderedAxes(wanted, ratio, ratio, violation)
    lo, hi = 0.0, ratio  # lo keeps the order, hi does not
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if order_margins(slice_axes(view, sun, mid), directions).min() >= margin:
            lo = mid
        else:
            hi = mid
    return OrderedAxes(slice_axes(view, sun, lo), ratio, lo, violation)


def eye_intervals(directions: np.ndarray, normal: np.ndarray, spacing: float) -> np.ndarray:
    """Per-pixel distance an eye ray travels between consecutive slices: d / |cos(angle(w_p, n))|."""
    return spacing / np.maximum(np.abs(directions @ normal), 1e-6)


@dataclass(frozen=True)
class LightFrame:
    """Orthographic projection along d_l fitted to the box: light-space (u, v) in [0, 1]^2 covers the box."""

    d_l: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    lo: np.ndarray  # (2,) minimum of (x . u_axis, x . v_axis) over the box corners
    size: np.ndarray  # (2,) extent

    def uv(self, points: np.ndarray) -> np.ndarray:
        return (np.stack([points @ self.u_axis, points @ self.v_axis], axis=-1) - self.lo) / self.size


def light_frame(sun: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> LightFrame:
    d_l = -sun / np.linalg.norm(sun)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d_l[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d_l, helper)
    u /= np.linalg.norm(u)
    v = np.cross(u, d_l)
    corners = box_corners(box_min, box_max)
    proj = np.stack([corners @ u, corners @ v], axis=1)
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    return LightFrame(d_l, u, v, lo, hi - lo)


def view_projection(camera, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """OpenGL clip-from-world matrix (column-vector convention) for the pinhole camera, with near and
    far planes fitted around the box."""
    f, r, u = camera.forward, camera.right, camera.true_up
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = r, u, -f
    view[:3, 3] = -view[:3, :3] @ camera.position
    depth = (box_corners(box_min, box_max) - camera.position) @ f
    far = max(float(depth.max()) * 1.01, 1e-3)
    near = max(float(depth.min()) * 0.99, far * 1e-5)
    t = 1.0 / math.tan(math.radians(camera.fov) / 2.0)
    aspect = camera.width / camera.height
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = t / aspect, t
    proj[2, 2], proj[2, 3] = -(far + near) / (far - near), -2.0 * far * near / (far - near)
    proj[3, 2] = -1.0
    return proj @ view


def light_projection(frame: LightFrame) -> np.ndarray:
    """Clip-from-world matrix of the orthographic light view: x, y = 2 uv - 1, depth flattened to 0."""
    m = np.zeros((4, 4))
    m[0, :3] = 2.0 * frame.u_axis / frame.size[0]
    m[0, 3] = -2.0 * frame.lo[0] / frame.size[0] - 1.0
    m[1, :3] = 2.0 * frame.v_axis / frame.size[1]
    m[1, 3] = -2.0 * frame.lo[1] / frame.size[1] - 1.0
    m[3, 3] = 1.0
    return m

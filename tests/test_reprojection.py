"""The ray marcher's temporal amortisation (`temporal = reproject`, docs/design.md §9) in sequences: which pixels
a frame marches, what the others take (the reprojected history, clamped where the scene changed; the fresh pixels
interpolated where the history never saw the point), and that a still sequence converges to the full render.
Expectations come from the full marcher's own image at the same frame: a fresh pixel is the same ray."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.method import render, render_sequence
from cloudbench.methods import gl
from cloudbench.methods.raymarch import BLOCK_ORDER
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method

from .test_sequences import SMALL

RAYMARCH = get_method("raymarch")
FULL = {"steps": 48}
CAMERA = "camera.position = [0.3, -4.0, 0.45]\n"


def _sequence(tmp_path, keys0: str, keys1: str, frames: int, pixels: int | tuple[int, int] = 32):
    """The small cumulus (32^2 x 16 voxels) at `pixels` (square, or width and height), animated from keys0 to
    keys1."""
    from cloudbench.scene import load_sequence

    width, height = (pixels, pixels) if isinstance(pixels, int) else pixels
    path = tmp_path / f"moving_{width}x{height}.toml"
    path.write_text(f"{SMALL.replace('resolution = [24, 24]', f'resolution = [{width}, {height}]')}\n"
                    f"[animation]\nframes = {frames}\n[[animation.key]]\nframe = 0\n{keys0}\n"
                    f"[[animation.key]]\nframe = {frames - 1}\n{keys1}\n")
    seq = load_sequence(path)
    return [seq.scene(i) for i in range(seq.frames)]


def _amortised(scenes, frames=1, **params):
    with gl.sharing():
        return render_sequence(RAYMARCH, scenes, {**FULL, "temporal": "reproject", **params}, warmup=0, frames=frames)


def _full(scenes):
    return [render(RAYMARCH, s, FULL, warmup=0, frames=1) for s in scenes]


def _fresh_mask(height: int, width: int, interleave: int, frame: int) -> np.ndarray:
    """The pixels frame `frame` marches, as numpy rows (row 0 at the top; GL's y = 0 is the bottom)."""
    n = int(round(np.sqrt(interleave)))
    ox, oy = BLOCK_ORDER[n][frame % (n * n)]
    x, y = np.meshgrid(np.arange(width), np.arange(height))
    return ((x % n == ox) & (y % n == oy))[::-1]


def _fresh_grid(image: np.ndarray, interleave: int, frame: int) -> tuple[np.ndarray, tuple[int, int], int]:
    """The fresh pixels of `image` (a full render of the frame) at block coordinates, in GL's orientation."""
    n = int(round(np.sqrt(interleave)))
    ox, oy = BLOCK_ORDER[n][frame % (n * n)]
    return image[::-1][oy::n, ox::n], (ox, oy), n


def _interpolated(grid: np.ndarray, offset, n: int, x: int, y: int) -> np.ndarray:
    """temporal.frag's fallback at GL pixel (x, y): the bilinear interpolation of the four fresh pixels around it."""
    fx, fy = (x - offset[0]) / n, (y - offset[1]) / n
    bx, by = int(np.floor(fx)), int(np.floor(fy))
    tx, ty = fx - bx, fy - by

    def at(i, j):
        return grid[np.clip(j, 0, grid.shape[0] - 1), np.clip(i, 0, grid.shape[1] - 1)]

    below = (1 - tx) * at(bx, by) + tx * at(bx + 1, by)
    above = (1 - tx) * at(bx, by + 1) + tx * at(bx + 1, by + 1)
    return (1 - ty) * below + ty * above


@pytest.mark.parametrize("interleave, pixels", [(4, 32), (16, 32), (16, (30, 23))],
                         ids=["2x2", "4x4", "4x4-partial-blocks"])
def test_a_still_sequence_is_the_full_render_at_every_frame(tmp_path, interleave, pixels):
    """Nothing changes: each frame marches its pixels and keeps the rest as they were, so after the first (which
    marches all) every frame is the full render, bit for bit; and the timed repeats of a frame march the same
    pixels from the same history (3 timed frames give the image 1 gives). At 30x23 the last blocks of a row and
    of a column are partial: their pixels are marched too."""
    scenes = _sequence(tmp_path, CAMERA, CAMERA, frames=5, pixels=pixels)
    full = _full(scenes[:1])[0]
    for sequence in (_amortised(scenes, interleave=interleave), _amortised(scenes, frames=3, interleave=interleave)):
        for r in sequence:
            assert np.array_equal(r.radiance, full.radiance) and np.array_equal(r.transmittance, full.transmittance)
    w, h = (pixels, pixels) if isinstance(pixels, int) else pixels
    n = int(round(np.sqrt(interleave)))
    marched = -(-w // n) * -(-h // n) / (w * h)  # one ray per block, a partial block's too
    assert [r.stats["temporal_marched_fraction"] for r in sequence] == [1.0] + [marched] * 4


@pytest.mark.parametrize("pixels", [32, (30, 23)], ids=["whole-blocks", "partial-blocks"])
def test_the_pixels_a_frame_marches_are_the_full_renders(tmp_path, pixels):
    """The camera moves; at each frame the pixels of that frame's place in the block order are the full marcher's
    (the same rays), and the others are not all (they are reprojected). At 30x23 the last column and row of
    blocks are partial: where the frame's place falls inside one, its pixel is marched too."""
    scenes = _sequence(tmp_path, CAMERA, "camera.position = [0.9, -3.9, 0.5]\n", frames=4, pixels=pixels)
    full, amortised = _full(scenes), _amortised(scenes, interleave=16)
    for k in range(1, len(scenes)):
        mask = _fresh_mask(*full[k].radiance.shape[:2], 16, k)
        assert np.array_equal(amortised[k].radiance[mask], full[k].radiance[mask]), k
        assert not np.array_equal(amortised[k].radiance[~mask], full[k].radiance[~mask]), k
        if pixels != 32:  # the partial blocks' own fresh pixels, in the last column and the top GL row
            edge = np.zeros_like(mask)
            edge[:, 28:] = edge[:3, :] = True  # numpy rows 0..2 are GL rows 20..22: the top, partial, block row
            assert (mask & edge).any(), k
            assert np.array_equal(amortised[k].radiance[mask & edge], full[k].radiance[mask & edge]), k


def test_a_frame_of_another_size_starts_without_history(tmp_path):
    """The image size changes mid-sequence: the first frame at the new size has no history at that size, so it
    marches every pixel (the full render); the next one amortises from it."""
    big = _sequence(tmp_path, CAMERA, CAMERA, frames=2)
    small = _sequence(tmp_path, CAMERA, CAMERA, frames=2, pixels=(30, 23))
    sequence = _amortised(big + small, interleave=16)
    assert [r.stats["temporal_marched_fraction"] for r in sequence] == [1.0, 1.0 / 16, 1.0, 8 * 6 / (30 * 23)]
    full = _full(small[:1])[0]
    for r in sequence[2:]:
        assert r.radiance.shape[:2] == (23, 30)
        assert np.array_equal(r.radiance, full.radiance) and np.array_equal(r.transmittance, full.transmittance)


@pytest.mark.parametrize("before, after", [("[-1.5, 0.0, 0.0]", "[-1.05, 0.0, 0.0]"),
                                           ("[0.0, 0.0, 1.2]", "[0.0, 0.0, 0.8]")], ids=["pan", "tilt"])
def test_history_is_rejected_where_the_reprojection_leaves_the_image(tmp_path, before, after):
    """The camera turns in place, toward the cloud, which enters at an edge (a pan of 6 degrees: the right edge; a
    tilt down: the bottom edge, so the image's y is read too): the points along the new edge's rays were never in
    the previous image. There, every pixel is the interpolation of the
    fresh pixels around it (computed here from the full render), not the history's edge."""
    scenes = _sequence(tmp_path, CAMERA + f"camera.look_at = {before}\n", CAMERA + f"camera.look_at = {after}\n",
                       frames=2)
    # no clamp: it would pull a wrongly kept history toward the fresh pixels and hide the fault
    full, amortised = _full(scenes), _amortised(scenes, interleave=4, history_clamp="none")
    prev, cam = scenes[0].camera, scenes[1].camera
    grid, offset, n = _fresh_grid(full[1].radiance, 4, 1)
    out = amortised[1].radiance[::-1]  # GL's orientation: out[y, x]
    rejected = seen = 0
    for y in range(cam.height):
        for x in range(cam.width):
            w = _ray(cam, x, y)
            z = w @ prev.forward
            uv = 0.5 + 0.5 * np.array([w @ prev.right, w @ prev.true_up]) / (z * _scale(prev))
            if (x - offset[0]) % n == 0 and (y - offset[1]) % n == 0 or (0.001 < uv).all() and (uv < 0.999).all():
                continue  # marched, or seen before (the margin: float rounding at the image's edge)
            if z > 0 and ((uv < 0) | (uv > 1)).any():
                expected = _interpolated(grid, offset, n, x, y)
                rejected += 1
                seen += expected.max() > 0.01 * full[1].radiance.max()
                assert np.allclose(out[y, x], expected, rtol=1e-5, atol=1e-7), (x, y)
    assert rejected >= cam.height and seen >= 10  # a band along the edge, where the cloud comes into view


def _scale(cam) -> np.ndarray:
    tan_half = np.tan(np.radians(cam.fov) / 2)
    return np.array([tan_half * cam.width / cam.height, tan_half])


def _ray(cam, x: int, y: int) -> np.ndarray:
    ndc = (np.array([x, y]) + 0.5) / np.array([cam.width, cam.height]) * 2 - 1
    w = cam.forward + ndc[0] * _scale(cam)[0] * cam.right + ndc[1] * _scale(cam)[1] * cam.true_up
    return w / np.linalg.norm(w)


def test_after_a_jump_cut_the_clamp_bounds_every_pixel_by_its_fresh_neighbours(tmp_path):
    """The camera jumps to the cloud's other side: the history shows another view. With the clamp every pixel
    lies in the range of the 4 x 4 fresh pixels around it, and the frame is nearer the full render than without
    the clamp. Only a little: 1.24 against 1.35 rel-L2 at 64x64 and interleave 16 (measured), a 16-pixel
    neighbourhood spans both cloud and sky, so the cut's ghost stays (what the animation experiment measures)."""
    scenes = _sequence(tmp_path, CAMERA, "camera.position = [-2.5, 3.0, 0.9]\n", frames=2, pixels=64)
    full = _full(scenes)
    clamped, free = (_amortised(scenes, interleave=16, history_clamp=c)[1] for c in ("minmax", "none"))
    grid, offset, n = _fresh_grid(full[1].radiance, 16, 1)
    out = clamped.radiance[::-1]
    for y in range(full[1].radiance.shape[0]):
        for x in range(full[1].radiance.shape[1]):
            bx, by = int(np.floor((x - offset[0]) / n)), int(np.floor((y - offset[1]) / n))
            ring = grid[np.clip(np.arange(by - 1, by + 3), 0, grid.shape[0] - 1)][
                :, np.clip(np.arange(bx - 1, bx + 3), 0, grid.shape[1] - 1)].reshape(-1, 3)
            assert (out[y, x] >= ring.min(0) - 1e-6).all() and (out[y, x] <= ring.max(0) + 1e-6).all(), (x, y)
    assert rel_l2(clamped.radiance, full[1].radiance) < rel_l2(free.radiance, full[1].radiance)


def test_a_camera_move_reprojects_the_history_nearer_than_keeping_it(tmp_path):
    """A step of the camera (0.16 sideways, 0.05 up, 64x64): reprojected to the middle of the occupied cells along
    each ray, the history is 0.066 rel-L2 from the full render of the new frame at interleave 4, against 0.088 for
    the old frame kept as it was (measured). Reprojected to the front of the first occupied cell instead (the
    cloud's radiance comes from inside it), it was 0.213, worse than not reprojecting; a y axis upside down or a
    depth of 0 are worse still. No clamp, to see the reprojection alone."""
    scenes = _sequence(tmp_path, CAMERA, "camera.position = [0.45, -3.95, 0.5]\n", frames=2, pixels=64)
    full = _full(scenes)
    moved = _amortised(scenes, interleave=4, history_clamp="none")[1]
    assert rel_l2(moved.radiance, full[1].radiance) < 0.9 * rel_l2(full[0].radiance, full[1].radiance)


def test_the_clamp_holds_where_the_sun_moved_under_a_still_camera(tmp_path):
    """The history is at the same pixels (no reprojection), but lit by the sun before: with the scene changed, each
    pixel is still bounded by its fresh neighbours."""
    scenes = _sequence(tmp_path, CAMERA + "sun.direction = [0.4, -0.3, 0.87]\n",
                       CAMERA + "sun.direction = [0.9, -0.35, 0.3]\n", frames=2)
    full = _full(scenes)
    out = _amortised(scenes, interleave=16)[1].radiance[::-1]
    grid, offset, n = _fresh_grid(full[1].radiance, 16, 1)
    for y in range(out.shape[0]):
        for x in range(out.shape[1]):
            bx, by = int(np.floor((x - offset[0]) / n)), int(np.floor((y - offset[1]) / n))
            ring = grid[np.clip(np.arange(by - 1, by + 3), 0, grid.shape[0] - 1)][
                :, np.clip(np.arange(bx - 1, bx + 3), 0, grid.shape[1] - 1)].reshape(-1, 3)
            assert (out[y, x] >= ring.min(0) - 1e-6).all() and (out[y, x] <= ring.max(0) + 1e-6).all(), (x, y)
    assert not np.array_equal(out, full[0].radiance[::-1])  # the clamp moved something


def test_an_amortised_frame_counts_its_own_fetches(tmp_path):
    """The counted costs are kept per session by scene and parameters; a still sequence's frames have the same
    scene, but an amortised frame marches a sixteenth of the pixels: its counts are its own, not frame 0's."""
    scenes = _sequence(tmp_path, CAMERA, CAMERA, frames=3)
    with gl.sharing():
        sequence = render_sequence(RAYMARCH, scenes, {**FULL, "temporal": "reproject", "interleave": 16}, warmup=0,
                                   frames=1, count=True)
    fetches = [r.stats["fetches_per_pixel"] for r in sequence]
    assert fetches[1] < 0.25 * fetches[0] and fetches[2] < 0.25 * fetches[0]

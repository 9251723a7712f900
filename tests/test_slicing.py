"""Slice geometry: the one module every slice method takes its planes, order and intervals from."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cloudbench.methods import slicing
from cloudbench.scene import load_scene

BOX = (np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5]))


def _unit(*v):
    v = np.array(v, dtype=np.float64)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("v_dot_l", [-0.9, -0.3, -0.02, 0.02, 0.3, 0.9])
def test_ratio_one_third_splits_the_angle_one_to_two(v_dot_l):
    v = _unit(0.2, -1.0, 0.1)
    u = _unit(*np.cross(v, [1.0, 0.0, 0.0]))
    l = math.sqrt(1 - v_dot_l**2) * u + v_dot_l * v
    axes = slicing.slice_axes(v, l, 1.0 / 3.0)
    assert axes.case == ("a" if v_dot_l <= 0 else "b")
    assert np.allclose(axes.eye_axis, v if v_dot_l <= 0 else -v)
    assert axes.theta_e == pytest.approx(axes.theta / 3, abs=1e-9)
    assert axes.theta_s == pytest.approx(2 * axes.theta / 3, abs=1e-9)
    assert np.dot(axes.normal, -l) >= 0  # increasing n . x is the way light travels
    assert axes.back_to_front == (v_dot_l <= 0)


def test_ratio_end_points():
    v, l = _unit(0, -1, 0.2), _unit(0.5, 0.3, 0.8)
    assert np.allclose(slicing.slice_axes(v, l, 0.0).normal, slicing.slice_axes(v, l, 0.0).eye_axis)
    assert np.allclose(slicing.slice_axes(v, l, 1.0).normal, -l)
    assert slicing.slice_axes(v, None, 1 / 3).case == "view"


def test_slices_tile_the_box():
    n = _unit(0.3, -0.8, 0.5)
    stack = slicing.slice_stack(n, 64, *BOX)
    assert stack.spacing == pytest.approx((np.abs(n) * (BOX[1] - BOX[0])).sum() / 64)
    area = 0.0
    for i in range(stack.n):
        tri = stack.vertices[stack.first[i]: stack.first[i] + stack.count[i]].reshape(-1, 3, 3).astype(np.float64)
        # every vertex on its plane and inside the box
        assert np.allclose(tri @ n, stack.plane(i), atol=1e-5)
        assert (tri >= BOX[0] - 1e-5).all() and (tri <= BOX[1] + 1e-5).all()
        area += 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    # midpoint rule over the slices integrates the box volume (2 x 2 x 1)
    assert area * stack.spacing == pytest.approx(4.0, rel=2e-3)


def test_eye_interval_and_light_interval():
    n = _unit(0.0, 0.0, 1.0)
    dirs = np.array([_unit(0, 0, -1), _unit(1, 0, -1)])
    np.testing.assert_allclose(slicing.eye_intervals(dirs, n, 0.1), [0.1, 0.1 * math.sqrt(2)])
    v, l = _unit(0, -1, 0.0), _unit(0, 1, 1)
    axes = slicing.slice_axes(v, l, 1 / 3)
    stack = slicing.slice_stack(axes.normal, 10, *BOX)
    assert slicing.light_interval(stack, axes) == pytest.approx(stack.spacing / math.cos(axes.theta_s))


def test_light_frame_covers_the_box():
    frame = slicing.light_frame(_unit(0.4, -0.3, 0.87), *BOX)
    uv = frame.uv(slicing.box_corners(*BOX))
    assert uv.min() == pytest.approx(0.0, abs=1e-12) and uv.max() == pytest.approx(1.0, abs=1e-12)
    clip = slicing.light_projection(frame) @ np.c_[slicing.box_corners(*BOX), np.ones(8)].T
    np.testing.assert_allclose(clip[:2].T, 2 * uv - 1, atol=1e-12)


def test_view_projection_matches_pixel_directions():
    """The GL camera and the references' camera agree: a point along pixel (i, j)'s ray lands on that
    pixel's centre (row 0 at the top)."""
    cam = load_scene("cumulus", ["camera.resolution=[40,30]"]).camera
    m = slicing.view_projection(cam, *BOX)
    dirs = cam.pixel_directions()
    for j, i in [(0, 0), (29, 39), (7, 23)]:
        p = cam.position + 4.0 * dirs[j, i]
        clip = m @ np.r_[p, 1.0]
        ndc = clip[:3] / clip[3]
        px = (ndc[0] + 1) / 2 * cam.width
        py = (1 - (ndc[1] + 1) / 2) * cam.height
        assert (px, py) == pytest.approx((i + 0.5, j + 0.5), abs=1e-6)
        assert -1 < ndc[2] < 1

"""Temporal metrics (cloudbench.metrics.temporal_errors, docs/design.md §16), against sequences whose answer is
known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cloudbench.metrics import temporal_errors

RNG = np.random.default_rng(3)
STILL = np.repeat(RNG.uniform(0.1, 1.0, (1, 6, 5, 3)), 8, axis=0)  # a still reference, 8 frames
MOVING = STILL * np.linspace(0.5, 1.5, 8)[:, None, None, None]  # a reference that brightens frame by frame


def test_a_method_that_follows_the_reference_has_no_temporal_error():
    out = temporal_errors(MOVING, MOVING)
    assert out["temporal_error"] == 0.0 and out["largest_jump"] == 0.0 and out["frame_rel_l2"] == [0.0] * 8


def test_a_bias_the_same_in_every_frame_is_not_temporal():
    out = temporal_errors(MOVING + 0.1, MOVING)
    assert out["temporal_error"] == pytest.approx(0.0, abs=1e-12) and min(out["frame_rel_l2"]) > 0.05


def test_flicker_in_a_still_scene():
    """I alternates R and (1 + a) R: every D_f is +-a R, so the temporal error and every jump are a."""
    a = 0.05
    flicker = STILL * np.where(np.arange(8) % 2, 1 + a, 1.0)[:, None, None, None]
    out = temporal_errors(flicker, STILL)
    assert out["temporal_error"] == pytest.approx(a) and out["largest_jump"] == pytest.approx(a)


def test_one_pop_is_found_at_its_frame():
    """A still scene whose image is (1 + a) R from frame 5 on: D_5 = a R and every other D_f is 0, so the
    largest jump is a at frame 5 and the temporal error a ||R|| / sqrt(7 ||R||^2) = a / sqrt(7)."""
    a = 0.2
    popped = STILL * np.where(np.arange(8) >= 5, 1 + a, 1.0)[:, None, None, None]
    out = temporal_errors(popped, STILL)
    assert out["largest_jump_frame"] == 5 and out["largest_jump"] == pytest.approx(a)
    assert out["temporal_error"] == pytest.approx(a / math.sqrt(7))
    # on a moving reference the same pop also scales every later change: D_f = a (R_f - R_{f-1}) after it
    moving = temporal_errors(MOVING * np.where(np.arange(8) >= 5, 1 + a, 1.0)[:, None, None, None], MOVING)
    assert moving["largest_jump_frame"] == 5 and moving["largest_jump"] == pytest.approx(a)


def test_one_frame_or_an_invalid_frame_has_no_number():
    one = temporal_errors(STILL[:1], STILL[:1])
    assert math.isnan(one["temporal_error"]) and one["largest_jump_frame"] is None
    broken = MOVING.copy()
    broken[3, 0, 0, 0] = np.nan
    out = temporal_errors(broken, MOVING)
    assert math.isnan(out["temporal_error"]) and all(math.isnan(e) for e in out["frame_rel_l2"])
    with pytest.raises(ValueError, match="expected the same"):
        temporal_errors(MOVING[:4], MOVING)


def test_a_black_reference_frame_does_not_hide_the_jump():
    """A reference frame of zeros (an empty volume's frame): the jump elsewhere is still found."""
    ref = STILL.copy()
    ref[2] = 0.0
    img = ref.copy()
    img[6:] *= 1.5  # a pop of 0.5 at frame 6; frame 2 followed exactly
    out = temporal_errors(img, ref)
    assert out["largest_jump_frame"] == 6 and out["largest_jump"] == pytest.approx(0.5)
    img[2] = 0.1  # light where the reference has none: an infinite relative jump, at frame 2
    assert temporal_errors(img, ref)["largest_jump_frame"] == 2

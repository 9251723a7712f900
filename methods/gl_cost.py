"""Cost accounting for GL methods, whatever the rasteriser (docs/design.md §11): the counts every frame
keeps as it issues work, the counting frame and the fill-rate floor.

Counts. Every frame counts its draw calls, compute dispatches, render-target switches and copies as it
issues them (GLMethod.draw, dispatch, use_target), and a samples-passed query around the timed frames gives
the fragments shaded.

Counting frame. Where the protocol asks (`render(count=True)`: experiments that report cost), after the timed
frames one untimed frame runs the same draws with every program compiled with COUNT_FETCHES: each invocation
counts its 3-D and 2-D texture fetches (and image loads) and adds them, with itself, to a storage buffer
(`cost_counts` in common.glsl, 64 slots per program, 64-bit counts). So fetches are counted exactly, not
derived; the tests check the counts against the geometry in numpy on a tiny scene.

Fill-rate floor (slice methods). With `floor_frames` > 0 the protocol also times the same draws with each
program compiled with FLOOR: a shader that does only the method's fetches and writes through the same
blending. The frame time over that floor says how much of the cost is the method's arithmetic.

A frame asks for its programs through `prog(key)`, which gives the plain program, or in these frames the
variant compiled for them; the frame code itself is the same in all three.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from . import gl

COST_BINDING = 7  # the storage-buffer binding of cost_counts (common.glsl)


class CostAccounting:
    """What GLMethod does for the counting and floor frames; it needs the method's programs (`programs`,
    `_program_specs`, `_compile`), context and `draw_frame`."""

    @staticmethod
    def _zero_counts():
        return {"draw_calls": 0, "dispatches": 0, "target_switches": 0, "copies": 0}


    def prog(self, key: str):
        if self.variant == "plain":
            return self.programs[key]
        if (key, self.variant) not in self._variants:
            vertex, shader, defines = self._program_specs[key]
            extra = {"count": {"COUNT_FETCHES": 1}, "floor": {"FLOOR": 1},
                     "floor_count": {"FLOOR": 1, "COUNT_FETCHES": 1}}[self.variant]
            self._variants[key, self.variant] = self._compile(vertex, shader, {**defines, **extra})
        variant = self._variants[key, self.variant]
        if key not in self._synced:  # once per counting or floor frame: the set-up uniforms; the frame sets the
            gl.copy_uniforms(self.programs[key], variant)  # rest on this program, and a second call keeps them
            self._synced.add(key)
        if self.variant in ("count", "floor_count"):
            gl.set_uniforms(variant, u_count_slot=list(self.programs).index(key))
        return variant

    def after_frames(self, frame_ms: float, floor_frames: int = 0, count: bool = False) -> dict:
        """After the timed frames and the read-back: the counting frame if asked, and the floor frames."""
        self.cost.update(self.counts, fragments=self.samples[-1] if self.samples else None)  # the last timed frame
        if count:
            self.count_frame()
        if floor_frames > 0 and self.has_floor:
            self.floor_ms = self.floor_frame_ms(floor_frames)
            return {"floor_frame_ms": self.floor_ms, "fill_rate_floor_ratio": frame_ms / self.floor_ms}
        return {}

    def count_state(self) -> tuple:
        """What besides the scene and the parameters fixes the draw sequence (a method that keeps state across
        a sequence's frames says which frame of it this is): part of the counted costs' key."""
        return ()

    def count_frame(self, floor: bool = False):
        """One untimed frame with the COUNT_FETCHES programs (of the FLOOR ones with `floor`: the tests check
        that they fetch what the method does); fills `self.cost`."""
        # The counts are a function of the draw sequence, which the scene and the parameters fix: counted once
        # per session (a sweep's repetitions and a resumed cell's twin share them).
        counted = gl.session_cache("counted")
        key = (self.name, self.scene.content_hash(), tuple(sorted(self.p.items())), floor, self.count_state())
        if counted is not None and key in counted:
            self.cost.update(counted[key])
            return
        slots = len(self.programs)
        buf = self.ctx.buffer(np.zeros(slots * gl.COST_SPREAD * gl.COST_WORDS, np.uint32).tobytes())
        try:
            buf.bind_to_storage_buffer(COST_BINDING)
            self.variant, self._synced = ("floor_count" if floor else "count"), set()
            self.counts = self._zero_counts()
            self._bound_target = None
            self.draw_frame()
            self.ctx.finish()
            gl.check(self.ctx, f"in the counting frame of method {self.name}")
            words = np.frombuffer(buf.read(), np.uint32).reshape(slots, gl.COST_SPREAD, 3, 2).astype(np.int64)
            counts = (words[..., 0] + (words[..., 1] << 32)).sum(axis=1)  # (slots, 3): 64-bit counts
        finally:
            self.variant = "plain"
            buf.release()
        compute = [i for i, key in enumerate(self.programs) if self._program_specs[key][0] is None]
        fragment = [i for i in range(slots) if i not in compute]
        cam = self.scene.camera
        fetches = int(counts[:, 1:].sum())
        update = {
            # the samples-passed query is read as 32 bits; the counter is 64
            "fragments_query": self.cost.get("fragments"), "fragments": int(counts[fragment, 0].sum()),
            "fragments_counted": int(counts[fragment, 0].sum()),
            "compute_invocations": int(counts[compute, 0].sum()),  # dispatched, idle lanes of a group included
            "texture_fetches_3d": int(counts[:, 1].sum()), "texture_fetches_2d": int(counts[:, 2].sum()),
            "texture_fetches": fetches, "fetches_per_pixel": fetches / (cam.width * cam.height),
            "fetch_count": "counted",  # by the counting frame's shader counters, not derived from the geometry
            **{f"program_fetches_{name}": int(counts[i, 1:].sum()) for i, name in enumerate(self.programs)},
            **{f"program_invocations_{name}": int(counts[i, 0]) for i, name in enumerate(self.programs)},
        }
        self.cost.update(update)
        self.counts = self._zero_counts()
        if counted is not None:
            counted[key] = update

    def floor_frame_ms(self, frames: int) -> float:
        """Median wall time of `frames` frames (after one warm-up) with the FLOOR programs."""
        self.variant = "floor"
        try:
            times = []
            for i in range(frames + 1):
                self._synced = set()
                t0 = time.perf_counter()
                self.counts = self._zero_counts()
                self._bound_target = None
                self.draw_frame()
                self.ctx.finish()
                if i:
                    times.append((time.perf_counter() - t0) * 1e3)
            gl.check(self.ctx, f"in the floor frames of method {self.name}")
        finally:
            self.variant = "plain"
        return float(statistics.median(times))

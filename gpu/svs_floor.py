"""The fixed cost of an SVS frame against the draws it cannot avoid.

SVS runs at 8x8 with 200 slices and an 8-texel shadow buffer, so that nothing is filled. The floor is 400
trivial draws (one program, a full-screen triangle, a constant colour) alternating between two 8x8 float
targets, as SVS alternates its eye and shadow buffers. It is timed in the same process and context, before
and after SVS, and its target is read back to show that it was filled. The script prints both times and
their ratio:

    .venv/bin/python gpu/svs_floor.py
"""

from __future__ import annotations

import statistics
import time

import moderngl
import numpy as np

from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

FULL_SCREEN = ("#version 430 core\nvoid main() { vec2 p = vec2(gl_VertexID & 1, gl_VertexID >> 1) * 4.0 - 1.0; "
               "gl_Position = vec4(p, 0.0, 1.0); }")
CONSTANT = "#version 430 core\nout vec4 colour;\nvoid main() { colour = vec4(0.9); }"


def _median_ms(work, repeats: int, warmup: int = 3) -> float:
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        work()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    scene = load_scene("cumulus", ["camera.resolution=[8,8]"])
    svs = get_method("svs")(scene, slices=200, shadow_resolution=8)
    svs.setup()
    svs.finish()
    ctx = svs.ctx
    vao = ctx.vertex_array(ctx.program(vertex_shader=FULL_SCREEN, fragment_shader=CONSTANT), [])
    targets = [ctx.framebuffer([ctx.texture((8, 8), 4, dtype="f4")]) for _ in range(2)]

    def floor():
        ctx.disable(moderngl.BLEND)
        for i in range(400):
            targets[i % 2].use()
            vao.render(moderngl.TRIANGLES, vertices=3)
        ctx.finish()

    def frame():
        svs.frame()
        svs.finish()

    try:
        before = _median_ms(floor, 20)
        frame_ms = _median_ms(frame, 20)
        after = _median_ms(floor, 20)
        filled = np.frombuffer(targets[0].read(components=4, dtype="f4"), np.float32)
        assert np.allclose(filled, 0.9), "the floor's draws did not fill their target"
    finally:
        svs.close()
    print(f"svs at 8x8, 200 slices: {frame_ms:.2f} ms a frame; 400 trivial draws between two 8x8 targets: "
          f"{before:.2f} ms before, {after:.2f} ms after; svs / floor {frame_ms / ((before + after) / 2):.2f}")


if __name__ == "__main__":
    main()

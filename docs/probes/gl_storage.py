"""What the GPU multigrid passes' storage rests on (methods/multigrid_gl.py), on this machine's GL, at cumulus's
fine grid (56 x 48 x 34 cells): a pass that reads six values a cell from buffers against the same from images;
and five per-cell products summed through a workgroup's shared memory and a barrier (one invocation adding the
64, or by halving) against a barrier-free run of 8 cells an invocation, and against no reduction at all, each
with its readback and float64 sum. The best of 3 repeats of 10 dispatches, ms a dispatch. Usage:
.venv/bin/python docs/probes/gl_storage.py"""

import time

import moderngl
import numpy as np

DIMS = (56, 48, 34)
CELLS = int(np.prod(DIMS))
GROUPS = [(n + 3) // 4 for n in DIMS]
HEAD = "#version 430\nlayout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;\nuniform ivec3 dims;\n"
SIX = "a + 0.5 * b - 0.3 * (c - d) - 0.2 * (e - f)"


def best_ms(ctx, prog, groups, after=None, repeats=10):
    best = float("inf")
    for _ in range(3):
        ctx.finish()
        t = time.perf_counter()
        for _ in range(repeats):
            prog.run(*groups)
            ctx.memory_barrier()
            if after:
                after()
        ctx.finish()
        best = min(best, (time.perf_counter() - t) / repeats * 1e3)
    return best


def storage(ctx):
    data = np.random.default_rng(0).random(CELLS * 4).astype("f4").tobytes()
    out = ctx.texture3d(DIMS, 4, dtype="f4")
    out.bind_to_image(0, read=True, write=True)
    names = "abcdef"
    for k in range(6):
        ctx.buffer(data).bind_to_storage_buffer(k)
        ctx.texture3d(DIMS, 4, data=data, dtype="f4").bind_to_image(k + 1, read=True, write=False)
    buffers = "".join(f"layout(std430, binding = {k}) buffer B{k} {{ vec4 v{k}[]; }};\n" for k in range(6))
    images = "".join(f"layout(rgba32f, binding = {k + 1}) uniform readonly image3D i{k};\n" for k in range(6))
    store = "layout(rgba32f, binding = 0) uniform image3D out_image;\n"
    guard = "ivec3 id = ivec3(gl_GlobalInvocationID); if (any(greaterThanEqual(id, dims))) return;\n"
    loads_b = "int i = id.x + dims.x * (id.y + dims.y * id.z);\n" + "".join(
        f"vec3 {n} = v{k}[i].rgb;\n" for k, n in enumerate(names))
    loads_i = "".join(f"vec3 {n} = imageLoad(i{k}, id).rgb;\n" for k, n in enumerate(names))
    for label, decl, loads in (("buffers", buffers, loads_b), ("images", images, loads_i)):
        prog = ctx.compute_shader(HEAD + decl + store + "void main() {\n" + guard + loads
                                  + f"imageStore(out_image, id, vec4(max({SIX}, 0.0), 0.0));\n}}\n")
        prog["dims"].value = DIMS
        print(f"six loads a cell from {label}: {best_ms(ctx, prog, GROUPS):.2f} ms")


def reduction(ctx):
    data = np.random.default_rng(1).random(CELLS * 4).astype("f4").tobytes()
    ctx.texture3d(DIMS, 4, data=data, dtype="f4").bind_to_image(0)
    ctx.texture3d(DIMS, 4, data=data, dtype="f4").bind_to_image(1)
    partials = ctx.buffer(reserve=int(np.prod(GROUPS)) * 64 * 80)
    partials.bind_to_storage_buffer(8)
    decl = ("layout(rgba32f, binding = 0) uniform image3D a;\nlayout(rgba32f, binding = 1) uniform image3D b;\n"
            "layout(std430, binding = 8) buffer P { vec4 partials[]; };\n")
    terms = ("vec3 x = imageLoad(a, c).rgb, y = imageLoad(b, c).rgb;\n"
             "t[0] += x * x; t[1] += x * y; t[2] += y * y; t[3] += x; t[4] += y;\n")
    start = "vec3 t[5];\nfor (int k = 0; k < 5; ++k) t[k] = vec3(0.0);\n"
    group = ("uint g = gl_WorkGroupID.x + gl_NumWorkGroups.x * (gl_WorkGroupID.y + gl_NumWorkGroups.y * "
             "gl_WorkGroupID.z);\n")
    one = "ivec3 c = ivec3(gl_GlobalInvocationID);\nif (all(lessThan(c, dims))) {\n" + terms + "}\n"
    shared = ("for (int k = 0; k < 5; ++k) sh[gl_LocalInvocationIndex][k] = t[k];\nmemoryBarrierShared();\n"
              "barrier();\n")
    write_group = "for (int k = 0; k < 5; ++k) partials[5u * g + uint(k)] = vec4(t[k], 0.0);\n"
    serial = (shared + "if (gl_LocalInvocationIndex == 0u) {\nfor (uint j = 1u; j < 64u; ++j)\n"
              "for (int k = 0; k < 5; ++k) t[k] += sh[j][k];\n" + write_group + "}\n")
    tree = (shared + "for (uint h = 32u; h > 0u; h /= 2u) {\nif (gl_LocalInvocationIndex < h)\n"
            "for (int k = 0; k < 5; ++k) sh[gl_LocalInvocationIndex][k] += sh[gl_LocalInvocationIndex + h][k];\n"
            "memoryBarrierShared();\nbarrier();\n}\nif (gl_LocalInvocationIndex == 0u) {\n"
            "for (int k = 0; k < 5; ++k) partials[5u * g + uint(k)] = vec4(sh[0][k], 0.0);\n}\n")
    runs = ("ivec3 r = ivec3(gl_GlobalInvocationID);\nfor (int s = 0; s < 8; ++s) {\n"
            "ivec3 c = ivec3(8 * r.x + s, r.y, r.z);\nif (all(lessThan(c, dims))) {\n" + terms + "}\n}\n"
            "uint i = gl_LocalInvocationIndex + 64u * g;\n"
            "for (int k = 0; k < 5; ++k) partials[5u * i + uint(k)] = vec4(t[k], 0.0);\n")
    none = "if (gl_LocalInvocationIndex == 0u) {\n" + write_group + "}\n"
    run_groups = [((DIMS[0] + 7) // 8 + 3) // 4, GROUPS[1], GROUPS[2]]
    cases = (("shared memory, one invocation adds", "shared vec3 sh[64][5];\n", one + group + serial, GROUPS, 1),
             ("shared memory, by halving", "shared vec3 sh[64][5];\n", one + group + tree, GROUPS, 1),
             ("runs of 8 cells, no barrier", "", group + runs, run_groups, 64),
             ("no reduction (the loads alone)", "", one + group + none, GROUPS, 1))
    for label, extra, body, groups, per_group in cases:
        prog = ctx.compute_shader(HEAD + decl + extra + "void main() {\n" + start + body + "}\n")
        prog["dims"].value = DIMS
        n = int(np.prod(groups)) * per_group

        def read(n=n):
            np.frombuffer(partials.read(size=n * 80), np.float32).reshape(n, 5, 4).astype(np.float64).sum(axis=0)

        print(f"five sums, {label}: {best_ms(ctx, prog, groups, read):.2f} ms")


if __name__ == "__main__":
    context = moderngl.create_standalone_context(backend="egl", require=430)
    storage(context)
    reduction(context)

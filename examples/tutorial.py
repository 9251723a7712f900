# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # cloudbench from Python
#
# cloudbench compares real-time cloud renderers (Behrens-Ratering slicing, Shadow-View Slices, ray marching) on
# one physical model against references: a deterministic single-scattering quadrature and Mitsuba 3. This
# notebook uses the library the command line is built on: load a scene, render two methods and compare them,
# sweep a method's slice count, and run one experiment and plot from its table.
#
# CI executes this file on every change (`bash .ci/docs`); the results site shows the executed copy.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import cloudbench as cb
from cloudbench.imageio import display_srgb, preview

work = Path(tempfile.mkdtemp(prefix="cloudbench-tutorial-"))  # every table this notebook writes goes here

# %% [markdown]
# ## A scene
#
# Scenes are TOML files; overrides use the same dotted keys as `cloudbench render -s`. `cumulus` is the paper's
# figure 4 cloud. A small image keeps the notebook quick on a CPU (Mesa's llvmpipe renders the GL methods).

# %%
scene = cb.load_scene("cumulus", ["camera.resolution=[64,64]"])
print(scene.name, scene.resolution, "sun toward", scene.sun.direction, "albedo", scene.medium.albedo)
{name: info.kind for name, info in cb.methods().items()}

# %% [markdown]
# ## Two methods, compared
#
# `cb.render` runs the shared measuring protocol (set-up timed apart, warm-up frames, the median of timed frames)
# and returns the images as numpy arrays. `cb.compare` gives the metrics every result row has; against the
# name of a reference method it renders (and caches) that reference for the same scene.

# %%
svs = cb.render(scene, "svs", slices=128)
br = cb.render(scene, "behrens_ratering", slices=128)
rows = {name: cb.compare(r, "reference") for name, r in (("svs", svs), ("behrens_ratering", br))}
for name, r in (("svs", svs), ("behrens_ratering", br)):
    e = rows[name]
    print(f"{name:17s} rel-L2 {e['rel_l2']:.4f}  CIEDE2000 {e['delta_e_mean']:.2f}  "
          f"frame {r.timings['frame_ms']:.1f} ms  memory {r.stats['memory_bytes'] / 2**20:.1f} MiB")
assert all(np.isfinite(e["rel_l2"]) and e["rel_l2"] < 0.2 for e in rows.values())

# %% [markdown]
# The images as `preview.png` shows them: `cloudbench.imageio.preview` is its display transform (the scene's
# background composited, its fixed exposure, clipped, the sRGB curve). Row 0 of an image is its top, which is
# matplotlib's default origin.

# %%
shown = (("svs", preview(scene, svs.radiance, svs.transmittance)),
         ("behrens_ratering", preview(scene, br.radiance, br.transmittance)),
         ("|svs - BR|", display_srgb(np.abs(svs.radiance - br.radiance), scene.exposure)))
fig, axes = plt.subplots(1, 3, figsize=(9, 3))
for ax, (title, image) in zip(axes, shown):
    ax.imshow(image)
    ax.set_title(title)
    ax.axis("off")
plt.show()

# %% [markdown]
# ## Error against slice count
#
# `cb.sweep` renders a method over the product of parameter values, scores every cell against the reference and
# returns the table (pandas). Refused cells are rows too, with the reason.

# %%
table = cb.sweep("cumulus", "svs", {"slices": [16, 32, 64, 128]}, ["camera.resolution=[64,64]"],
                 out=work / "sweep")
table[["param_slices", "rel_l2", "delta_e_mean", "frame_ms", "memory_bytes"]]

# %%
ok = table[table["status"] == "ok"].sort_values("param_slices")
fig, ax = plt.subplots(figsize=(4.5, 3))
ax.loglog(ok["param_slices"], ok["rel_l2"], "o-")
ax.set_xlabel("slices")
ax.set_ylabel("relative L2 against the quadrature")
ax.set_title("svs on cumulus, 64x64")
plt.show()
# more slices, less error: the first and the last cell of the sweep
assert ok["rel_l2"].iloc[-1] < ok["rel_l2"].iloc[0]

# %% [markdown]
# ## An experiment
#
# `cb.run` runs a registered experiment (its quick, CI-sized version here) and returns its table; the report and
# figures are written beside it. `table.attrs["problems"]` lists whatever its verdict failed.

# %%
{name: info.title for name, info in cb.experiments().items()}

# %%
fig4 = cb.run("fig4", quick=True, out=work / "fig4", progress=False)
assert fig4.attrs["problems"] == [], fig4.attrs["problems"]
fig4[["method", "rel_l2", "delta_e_mean", "frame_ms"]].sort_values("rel_l2")

# %%
ok = fig4[fig4["status"] == "ok"]
fig, ax = plt.subplots(figsize=(4.5, 3))
for method, rows in ok.groupby("method"):
    ax.scatter(rows["frame_ms"], rows["rel_l2"], label=method)
ax.set_xscale("log")
ax.set_xlabel("median frame time [ms] (this machine)")
ax.set_ylabel("relative L2")
ax.legend(fontsize=7)
ax.set_title("fig4, quick")
plt.show()

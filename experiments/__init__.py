"""Experiment registry: each module has `main(quick: bool, output: str | None) -> int`."""

from __future__ import annotations

import importlib

from cloudbench.errors import ParameterError

EXPERIMENTS = {"fig4": "experiments.fig4"}


def get_experiment(name: str):
    if name not in EXPERIMENTS:
        raise ParameterError(f"experiment {name!r}: unknown (available: {', '.join(EXPERIMENTS)})")
    return importlib.import_module(EXPERIMENTS[name])

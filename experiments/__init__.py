"""The experiment plug-ins: each module is a short declaration, `EXPERIMENT = Experiment(...)`, over the
shared runner (`cloudbench.experiment`), with one entry below. `thresholds.toml` holds the CI accuracy
gate that `cloudbench check` reads; tests read their thresholds from it too."""

REGISTRY: dict[str, str] = {name: f"cloudbench.experiments.{name}:EXPERIMENT" for name in
                            ("fig4", "error_vs_time", "angle_ratio", "sun_angle", "interval", "shadow_memory",
                             "stability", "multiple_scattering", "disort", "frame_cost", "animation", "suite")}

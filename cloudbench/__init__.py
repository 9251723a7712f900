"""cloudbench: a benchmark harness for slice-based cloud rendering against path-traced ground truth."""

__version__ = "0.1.0"

"""The scene model (`model`), its document schema (`schema`), volume files (`volumes`, OpenVDB in `vdb`) and
the loader."""

from .loader import (
                     Generator,
                     Sequence,
                     apply_overrides,
                     available_scenes,
                     load_scene,
                     load_sequence,
                     resolve_scene_path,
                     scene_from_dict,
                     scene_to_doc,
)
from .model import Camera, Medium, Scene, Sun, Volume
from .schema import parse_override

__all__ = ["Camera", "Generator", "Medium", "Scene", "Sequence", "Sun", "Volume", "apply_overrides", "available_scenes",
           "load_scene", "load_sequence", "parse_override", "resolve_scene_path", "scene_from_dict", "scene_to_doc"]

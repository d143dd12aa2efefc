"""Scenes: the typed, validated description of one run (material, source, cell, dynamics, numerics, output).

The bottom layer of heapflow: it imports no other part of the package.
"""

from .resources import check_resources, estimate_bytes
from .scene import (
    SCHEMA,
    TOP_LEVEL,
    KeySpec,
    Scene,
    SceneError,
    builtin_scenes,
    load_scene,
    parse_override,
    scene_from_toml,
)

__all__ = [
    "SCHEMA",
    "TOP_LEVEL",
    "KeySpec",
    "Scene",
    "SceneError",
    "builtin_scenes",
    "check_resources",
    "estimate_bytes",
    "load_scene",
    "parse_override",
    "scene_from_toml",
]

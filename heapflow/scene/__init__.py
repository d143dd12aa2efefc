"""Scenes: the typed, validated description of one run (material, source, cell, dynamics, numerics, output).

The bottom layer of heapflow: it imports no other part of the package.  :mod:`.sections`
declares every key as a typed dataclass field, :mod:`.schema` what a key's metadata
holds, :mod:`.scene` the Scene, its loading, TOML and the one parser of overrides.
"""

from .resources import OutputSize, check_resources
from .scene import (
    BASE,
    SCHEMA,
    SECTIONS,
    TOP_LEVEL,
    Scene,
    builtin_scenes,
    key_spec,
    load_scene,
    parse_override,
    parse_value,
    scene_from_toml,
    scene_text,
)
from .schema import KeySpec, SceneError, check_value
from .sections import (
    ENGINES,
    JUMP_LAWS,
    OUTPUT_FIELDS,
    SOLVERS,
    Automaton,
    Cell,
    Dynamics,
    Material,
    Numerics,
    Output,
    Solver,
    Source,
)

__all__ = [
    "BASE",
    "ENGINES",
    "JUMP_LAWS",
    "OUTPUT_FIELDS",
    "SCHEMA",
    "SECTIONS",
    "SOLVERS",
    "TOP_LEVEL",
    "Automaton",
    "Cell",
    "Dynamics",
    "KeySpec",
    "Material",
    "Numerics",
    "Output",
    "OutputSize",
    "Scene",
    "SceneError",
    "Solver",
    "Source",
    "builtin_scenes",
    "check_resources",
    "check_value",
    "key_spec",
    "load_scene",
    "parse_override",
    "parse_value",
    "scene_from_toml",
    "scene_text",
]

"""Engines: what turns a scene into snapshots. ``pde`` (the transient model on py-pde) and ``automaton``.

Each engine follows :class:`heapflow.engines.base.Engine`; :data:`ENGINES` finds it by the
scene's ``engine`` name, so the driver knows no engine by name.  A later engine is one more
module with a class like :class:`AutomatonEngine`, and one more entry here (and in the
scene's ``engine`` choices).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..scene import check_resources
from .automaton import AutomatonEngine
from .base import Emit, Engine, EngineClass, EngineError, Outcome, Progress, ResumeError, Snapshot, SteadyWindow
from .pde import PDEEngine

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = [
    "ENGINES",
    "AutomatonEngine",
    "Emit",
    "Engine",
    "EngineClass",
    "EngineError",
    "Outcome",
    "PDEEngine",
    "Progress",
    "ResumeError",
    "Snapshot",
    "SteadyWindow",
    "engine_class",
    "make_engine",
]

#: scene.engine -> the engine's class (called with the scene).
ENGINES: dict[str, EngineClass] = {
    PDEEngine.name: PDEEngine,
    AutomatonEngine.name: AutomatonEngine,
}


def engine_class(scene: Scene) -> EngineClass:
    """The class of ``scene``'s engine (``scene.engine``); a KeyError names the unknown engine."""
    try:
        return ENGINES[scene.engine]
    except KeyError:
        raise KeyError(f"no engine {scene.engine!r}; the engines are {', '.join(ENGINES)}") from None


def make_engine(scene: Scene) -> Engine:
    """The engine of ``scene``, built for it, after its output size passed the resource guard."""
    cls = engine_class(scene)
    check_resources(scene, "run", cls.output_size(scene))
    return cls(scene)

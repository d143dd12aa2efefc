"""Engines: what turns a scene into snapshots. ``pde`` (the transient model on py-pde) and ``automaton``.

Each engine follows :class:`heapflow.engines.base.Engine`; :data:`ENGINES` finds it by the
scene's ``engine`` name, so the driver knows no engine by name.  A later engine is one more
module with a class like :class:`AutomatonEngine`, and one more entry here (and in the
scene's ``engine`` choices).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from .automaton import AutomatonEngine
from .base import Emit, Engine, EngineError, Outcome, Progress, ResumeError, Snapshot, SteadyWindow
from .pde import PDEEngine

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = [
    "ENGINES",
    "AutomatonEngine",
    "Emit",
    "Engine",
    "EngineError",
    "Outcome",
    "PDEEngine",
    "Progress",
    "ResumeError",
    "Snapshot",
    "SteadyWindow",
    "make_engine",
]

#: scene.engine -> the engine's class (called with the scene).
ENGINES: dict[str, Callable[[Scene], Engine]] = {
    PDEEngine.name: PDEEngine,
    AutomatonEngine.name: AutomatonEngine,
}


def make_engine(scene: Scene) -> Engine:
    """The engine of ``scene`` (``scene.engine``), built for it; a KeyError names the unknown engine."""
    try:
        factory = ENGINES[scene.engine]
    except KeyError:
        raise KeyError(f"no engine {scene.engine!r}; the engines are {', '.join(ENGINES)}") from None
    return factory(scene)

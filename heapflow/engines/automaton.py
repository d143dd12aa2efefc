"""The lattice automaton of Alonso, Hovi and Herrmann (Phys. Rev. E 58, 1998), compiled with numba.

A row of ``N = width / delta`` columns of width ``delta`` (``material.jump_length``)
holds whole grains; each grain adds one height step ``a = height_step * delta``
(``automaton.height_step``, 1 by default: square grains in the cell's cross-section),
so a grain is an area ``a delta`` and the time per grain is ``a delta / W``.
Grains are poured one at a time with energy ``e0 = Z0``; a grain on column ``c``
moving in direction ``dir`` jumps to ``c' = c + dir`` and its energy per unit weight
becomes (heights in m, so the rule does not involve a; see docs/model.md for the
limit a -> 0, in which the lattice slope tends to theta_c)

    e' = r (e + h_c - h_c')                    (the paper's Eq. 2, divided by m g)

The rules the paper leaves open, as heapflow fixes them (docs/model.md):

1. Landing: a centre pour drops the grain, with ``e = e0``, on one of the two
   central columns at random (for odd N, on the central one), and it sets off
   towards the lower of that column's two neighbours, left or right at random
   (fair, seeded) when they are level.  A side pour lands on column 0 and moves
   right.  Two literal readings of "left or right at random" fail: sending the
   grains from the left central column always left and from the right one always
   right decouples the halves, whose masses then drift apart like a random walk
   (by about sqrt(grains) grains); choosing the direction at random on either
   column sends half of the grains across a level top, where a slow grain
   (``r e0 < u``) is trapped, and the two central columns grow into a tower.
2. Trapping: a grain on ``c`` makes the jump to ``c'`` only if it arrives there with
   ``e' >= u``; otherwise it stops on ``c``, which grows by one grain.  This one rule
   also decides a grain facing a higher column: it climbs only if it arrives with
   at least u (``e' < 0`` means it cannot climb at all).  It is the reading of "the
   grains jump until their kinetic energy is less than u" under which slopes
   organise to ``theta_c``: on a slope s the energy tends to ``r s delta / (1 - r)``,
   which is at least u exactly when ``s >= (1 - r) u / (r delta)``.  (Trapping a
   grain on ``c'`` after it arrives below u instead lets no grain ever leave a
   plateau, and the heap grows as a two-column tower.)
3. Wall: a grain on the last column whose next jump would leave the cell stops there.
   Open edge: beyond the last column lies the floor (height 0); the grain leaves if
   that jump brings it there with at least u, and is counted as outflow.
4. Noise (off by default): ``threshold`` draws the trap energy of each jump
   uniformly from ``u (1 +- amplitude)``; ``jump`` makes a jump two columns long
   with probability ``amplitude``.

The random generator is xorshift64*, its state carried in an array, so that a
run is a deterministic function of ``automaton.seed`` and can be continued.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numba as nb
import numpy as np

from ..model import CellGrid
from ..scene import OutputSize
from .base import Emit, Outcome, Progress, ResumeError, Snapshot, SteadyWindow

if TYPE_CHECKING:
    from collections.abc import Mapping

    from numpy.typing import NDArray

    from ..scene import Scene

__all__ = ["POUR_CHUNK", "Automaton", "AutomatonEngine", "downhill_slope"]

#: Grains of one compiled call: 3 to 5 * 10^8 jumps a second and at most a few hundred jumps a grain
#: (800 columns) make a call last well under a second, so a signal is honoured within one.
POUR_CHUNK = 200_000

NOISE = {"none": 0, "threshold": 1, "jump": 2}


@nb.njit(cache=True)
def _next_random(state):  # pragma: no cover - compiled
    """xorshift64*: a uniform float in [0, 1) from the uint64 state array (advanced in place)."""
    x = state[0]
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    state[0] = x
    return float((x * np.uint64(2685821657736338717)) >> np.uint64(11)) / 9007199254740992.0


@nb.njit(cache=True)
def pour(heights, grains, rng, params, counts):  # pragma: no cover - compiled
    """Pour ``grains`` grains onto ``heights`` (int64 columns, changed in place).

    ``params = (e0, r, u, step, centre, open_edge, noise, amplitude)``;
    ``counts`` (int64) accumulates ``[poured, jumps, outflow]``.
    """
    e0, r, u, step = params[0], params[1], params[2], params[3]
    centre = params[4] != 0.0
    open_edge = params[5] != 0.0
    noise = int(params[6])
    amplitude = params[7]
    n = heights.size
    for _ in range(grains):
        if centre:
            c = (n - 1) // 2 if _next_random(rng) < 0.5 else n // 2
            left = heights[c - 1] if c > 0 else heights[c]
            right = heights[c + 1] if c < n - 1 else heights[c]
            if left < right:
                direction = -1
            elif right < left:
                direction = 1
            else:
                direction = -1 if _next_random(rng) < 0.5 else 1
        else:
            direction = 1
            c = 0
        e = e0
        while True:
            jump = 1
            if noise == 2 and _next_random(rng) < amplitude:
                jump = 2
            nxt = c + direction * jump
            outside = nxt < 0 or nxt >= n
            if outside and not open_edge:
                heights[c] += 1  # a wall: the grain stops against it
                break
            below = 0 if outside else heights[nxt]  # beyond an open edge lies the floor
            arrival = r * (e + (heights[c] - below) * step)
            threshold = u
            if noise == 1:
                threshold = u * (1.0 + amplitude * (2.0 * _next_random(rng) - 1.0))
            if arrival < threshold:
                heights[c] += 1  # the jump would leave it below u (or it cannot climb): it stops here
                break
            counts[1] += 1
            if outside:
                counts[2] += 1  # jumped off the open edge
                break
            e = arrival
            c = nxt
        counts[0] += 1


@dataclass
class Automaton:
    """State and parameters of one automaton: the column heights, the generator, the counters."""

    columns: int
    params: np.ndarray
    step: float
    heights: np.ndarray
    rng: np.ndarray
    counts: np.ndarray

    @classmethod
    def from_scene(cls, scene: Scene) -> Automaton:
        m, src, auto = scene.material, scene.source, scene.automaton
        columns = round(scene.cell.width / m.jump_length)
        step = auto.height_step * m.jump_length  # the height a grain adds to its column, a
        params = np.array(
            [
                src.drop_height,
                m.restitution,
                m.trap_energy,
                step,
                1.0 if src.position == "center" else 0.0,
                1.0 if scene.cell.boundary == "open" else 0.0,
                float(NOISE[auto.noise]),
                auto.noise_amplitude,
            ]
        )
        # splitmix64 of the seed, so that small seeds give well-mixed, non-zero states
        z = (auto.seed + 0x9E3779B97F4A7C15) % 2**64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) % 2**64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) % 2**64
        z ^= z >> 31
        rng = np.array([z or 1], dtype=np.uint64)
        return cls(columns, params, step, np.zeros(columns, dtype=np.int64), rng, np.zeros(3, dtype=np.int64))

    def pour(self, grains: int) -> None:
        """Pour ``grains`` grains, in compiled calls of at most :data:`POUR_CHUNK` (the random state and the
        counts carry over, so the heap is the same): between them a Ctrl-C or SIGTERM is raised."""
        left = int(grains)
        while left > 0:
            chunk = min(left, POUR_CHUNK)
            pour(self.heights, chunk, self.rng, self.params, self.counts)
            left -= chunk

    @property
    def poured(self) -> int:
        return int(self.counts[0])

    @property
    def jumps(self) -> int:
        return int(self.counts[1])

    @property
    def outflow(self) -> int:
        return int(self.counts[2])

    def stationary_slope(self, grains: int, column_width: float, samples: int = 20) -> float:
        """The mean slope of the stationary heap: pour ``grains`` to reach it, then ``samples`` times
        ``grains // samples`` more, and fit a line to the mean profile over the middle 80 % of the cell
        (``column_width``: the jump length, m)."""
        self.pour(grains)
        profiles = []
        for _ in range(samples):
            self.pour(grains // samples)
            profiles.append(self.height())
        h = np.mean(profiles, axis=0)
        x = (np.arange(self.columns) + 0.5) * column_width
        inner = slice(self.columns // 10, self.columns - self.columns // 10)
        return float(-np.polyfit(x[inner], h[inner], 1)[0])

    def height(self) -> np.ndarray:
        """Column heights in m."""
        return self.heights * self.step


def downhill_slope(h: np.ndarray, grid: Any) -> np.ndarray:
    """-dh/d(distance) by central differences (one-sided at the ends)."""
    slope = -np.gradient(h, grid.x)
    return np.where(grid.x < grid.source_x, -slope, slope)


class AutomatonEngine:
    """The automaton of a scene as an engine (``engine = "automaton"``): a snapshot every
    ``automaton.snapshot_every`` grains, up to ``automaton.grains``.

    Time is the grain count turned into seconds through the flux, ``t = grains * a * delta / W``
    (``a = automaton.height_step * delta``, the height of a grain).
    The steady window is the last half of the snapshots.  Not resumable (a run takes seconds):
    an interrupted run keeps its partial file, and is run again.
    """

    name: ClassVar[str] = "automaton"
    title: ClassVar[str] = "heapflow automaton run"
    resumable: ClassVar[bool] = False
    steady_window: ClassVar[SteadyWindow] = "last"

    @staticmethod
    def output_size(scene: Scene) -> OutputSize:
        """The run's snapshots: the fields and ``t`` on every column, every ``automaton.snapshot_every`` grains."""
        columns = round(scene.cell.width / scene.material.jump_length)
        snapshots = scene.automaton.grains // scene.automaton.snapshot_every + 1
        return OutputSize(snapshots, columns * (len(scene.output.variables) + 1), "automaton.snapshot_every")

    def __init__(self, scene: Scene) -> None:
        self.auto = auto = Automaton.from_scene(scene)
        delta = scene.material.jump_length
        self.grid = CellGrid(
            width=auto.columns * delta,
            nx=auto.columns,
            source_x=0.5 * auto.columns * delta if scene.source.position == "center" else 0.0,
        )
        self.names: tuple[str, ...] = tuple(n for n in scene.output.variables if n in ("height", "slope"))
        self.state_shape: tuple[int, int] | None = None
        self.dx: float = delta
        self.grain_time = auto.step * delta / scene.source.flux  # a grain is an area a * delta
        self.every = scene.automaton.snapshot_every
        self.total = scene.automaton.grains
        self.window: int = max(2, (self.total // self.every + 2) // 2)
        self.progress = Progress(self.total, "grain", "heapflow automaton")

    def restore(
        self,
        times: NDArray[np.float64],
        states: NDArray[np.float64],
        series: Mapping[str, NDArray[np.float64]],
        checkpoint: Mapping[str, NDArray[np.float64]] | None = None,
    ) -> list[Snapshot]:
        raise ResumeError("automaton runs are not resumable; run again")

    def run(self, emit: Emit) -> Outcome:
        auto, every, total = self.auto, self.every, self.total
        times: collections.deque[float] = collections.deque(maxlen=self.window)

        def snapshot() -> None:
            t = auto.poured * self.grain_time
            h = auto.height()
            fields = {"height": h}
            if "slope" in self.names:
                fields["slope"] = downhill_slope(h, self.grid)
            emit(Snapshot(t, fields, h, None, float(auto.poured)))
            times.append(t)

        interrupted = False
        try:
            snapshot()
            while auto.poured + every <= total:
                auto.pour(every)
                snapshot()
        except KeyboardInterrupt:
            interrupted = True
        attrs = {
            "engine": "automaton",
            "steady_window": f"the last half of the snapshots, t >= {times[0]:g} s" if times else "none",
            "grains_poured": str(auto.poured),
            "grain_jumps": str(auto.jumps),
            "grains_out": str(auto.outflow),
        }
        if interrupted:
            return Outcome(f"after {auto.poured} grains", interrupted=True, attrs=attrs)
        return Outcome(f"poured automaton.grains = {total} grains", attrs=attrs)

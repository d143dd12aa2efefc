"""The lattice automaton of Alonso, Hovi and Herrmann (Phys. Rev. E 58, 1998), compiled with numba.

A row of ``N = width / delta`` columns of width ``delta`` (``material.jump_length``)
holds whole grains; each grain adds one height step ``a = delta`` (square grains
in the cell's cross-section, so a grain is an area ``delta^2`` and the time
per grain is ``delta^2 / W``).  Grains are poured one at a time with energy
``e0 = Z0``; a grain on column ``c`` moving in direction ``dir`` jumps to
``c' = c + dir`` and its energy per unit weight becomes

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
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numba as nb
import numpy as np
import xarray as xr

if TYPE_CHECKING:
    from .scene import Scene

__all__ = ["Automaton", "run_automaton"]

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
        step = m.jump_length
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
        pour(self.heights, grains, self.rng, self.params, self.counts)

    @property
    def poured(self) -> int:
        return int(self.counts[0])

    @property
    def jumps(self) -> int:
        return int(self.counts[1])

    @property
    def outflow(self) -> int:
        return int(self.counts[2])

    def height(self) -> np.ndarray:
        """Column heights in m."""
        return self.heights * self.step


def run_automaton(
    scene: Scene,
    path: str | os.PathLike[str] | None = None,
    *,
    progress: bool = False,
    history: str | None = None,
    overwrite: bool = False,
) -> xr.Dataset:
    """Run the automaton of ``scene``: snapshots every ``automaton.snapshot_every`` grains.

    Time is the grain count turned into seconds through the flux,
    ``t = grains * delta^2 / W``.  The derived results come from the same
    analysis as the PDE's, over the last half of the snapshots.
    """
    from .analysis import fit_translation, mass_balance_error
    from .grid import CellGrid
    from .output import SnapshotFile, SnapshotMemory, finish_run, global_attributes

    auto = Automaton.from_scene(scene)
    delta = scene.material.jump_length
    grid = CellGrid(
        width=auto.columns * delta,
        nx=auto.columns,
        source_x=0.5 * auto.columns * delta if scene.source.position == "center" else 0.0,
    )
    names = tuple(n for n in scene.output.variables if n in ("height", "slope"))
    unavailable = [n for n in scene.output.variables if n not in names]
    attrs = global_attributes(scene, f"heapflow automaton run: {scene.name}", "run")
    if history:
        attrs["history"] = history
    sink: Any = SnapshotFile(path, attrs, grid, names, overwrite=overwrite) if path else SnapshotMemory(names)
    grain_time = delta * delta / scene.source.flux
    every = scene.automaton.snapshot_every
    total = scene.automaton.grains
    n_snap = total // every
    window: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=max(2, (n_snap + 2) // 2))
    times, areas = [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, unit="grain", desc="heapflow automaton", disable=None, mininterval=0.5)

    def snapshot() -> None:
        t = auto.poured * grain_time
        h = auto.height()
        fields = {"height": h}
        if "slope" in names:
            fields["slope"] = _downhill_slope(h, grid)
        sink.append(t, fields)
        times.append(t)
        areas.append(float(h.sum() * delta))
        window.append((t, h.copy()))

    started = time.perf_counter()
    reason = f"poured automaton.grains = {total} grains"
    try:
        snapshot()
        while auto.poured + every <= total:
            auto.pour(every)
            snapshot()
            if bar is not None:
                bar.update(every)
    except KeyboardInterrupt:
        reason = f"User interrupted simulation after {auto.poured} grains"
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    derived: dict[str, tuple[tuple[str, ...], Any]] = {}
    if scene.cell.boundary == "walls":
        derived["mass_balance_error"] = ((), mass_balance_error(times, areas, scene.source.flux))
    if len(window) >= 2:
        heights = xr.DataArray(
            np.array([w[1] for w in window]), dims=("t", "x"), coords={"t": [w[0] for w in window], "x": grid.x}
        )
        fit = fit_translation(heights)
        derived["translation_speed"] = ((), fit.speed)
        derived["steady_shape"] = (("x",), fit.shape.values)
        derived["translation_residual"] = ((), fit.residual)
    run_attrs = {
        "stop_reason": reason,
        "engine": "automaton",
        "steady_window": f"the last half of the snapshots, t >= {window[0][0]:g} s",
        "grains_poured": str(auto.poured),
        "grain_jumps": str(auto.jumps),
        "grains_out": str(auto.outflow),
        "wall_time_seconds": f"{wall:.3f}",
    }
    if unavailable:
        run_attrs["unavailable_variables"] = ", ".join(unavailable)
    return finish_run(sink, grid, derived, {**attrs, **run_attrs})


def _downhill_slope(h: np.ndarray, grid: Any) -> np.ndarray:
    """-dh/d(distance) by central differences (one-sided at the ends)."""
    slope = -np.gradient(h, grid.x)
    return np.where(grid.x < grid.source_x, -slope, slope)

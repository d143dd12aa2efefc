"""The toe's cell-by-cell filling, seen in the heap's bulk: why bdf2's steps grow with the cells on lead-beads.

issue 13 asks each doubling of the cells to cost at most 2.5 times the previous.  The steps of a run grow
by 1.38, 1.33, 1.27 a doubling from nx = 200 to 1600 on lead-beads (docs/performance.md), and tip_error.py
found the step set by one cell of the thin layer ahead of the toe.  The oracle that leaves the whole thin
layer out of the error norm still grows the steps (1.33, 1.26, 1.14).  This script shows what sets them
in the heap itself: the semi-discrete solution's own oscillation at the toe's cell-filling frequency.

On lead-beads the grains thrown from the centre build two rims at the walls, whose inner toes walk back
towards the crater at the centre.  The toe advances one cell at a time, so the flowing surface's inflow
to the toe is a sawtooth of period ``dx / v_toe``.  The surface equilibrates at ``D / dx^2``, far faster,
so every flowing cell's ``dh/dt`` carries that sawtooth.  For each nx the script runs lead-beads to
t = 340 s, output every 0.02 s (bdf2's dense output; it does not move the steps).  In the window from
300 to 340 s it measures:

* the toe's position (the innermost cell of the right rim with ``h > jump_length``, `phi`'s floor), its
  speed, and the filling frequency ``f = |v_toe| / dx``;
* at a bulk cell 2 cm inside the toe (x = 18 cm of 20), after a cubic trend in time is taken off:
  * the frequency of the largest peak of ``dh/dt``'s spectrum (Hann window), over ``f``;
  * the height's oscillation amplitude ``a`` (the rms of the detrended ``h``, times sqrt 2);
  * ``a`` in that cell's tolerance units ``atol + rtol h``;
* bdf2's accepted steps in the window, and those steps per filling period;
* the peak and the amplitude again from scipy's BDF (``numerics.solver = "persistent-bdf"``), an independent
  integrator with its own steps and error control: the oscillation is the semi-discrete solution's, not bdf2's;
* BDF2's local error on that oscillation at the window's mean step ``h_step``: ``(2/9) a (2 pi f
  h_step)^3``, in the cell's tolerance units.  It is about one unit where the bulk alone would set
  the step.

    python experiments/toe_sawtooth.py [--write]   # about 1.5 minutes; --write: the table into docs/performance.md
                                                   # and the figure experiments/toe_sawtooth.png

The counters and the spectra are exact (they do not depend on the machine's load).
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import measured_at, write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
FIGURE = Path(__file__).with_suffix(".png")
BEGIN = "<!-- toe_sawtooth: begin (written by experiments/toe_sawtooth.py --write) -->"
END = "<!-- toe_sawtooth: end -->"
NXS = (200, 400, 800, 1600)
#: The window of simulated time (s): the toes walk inwards, the crater is still bare.
T_FROM, T_TO = 300.0, 340.0
OUTPUT_INTERVAL = 0.02
#: The bulk cell (m from the left wall), 2 cm inside the right rim's toe over the window.
X_BULK = 0.18
#: BDF2's error constant (the local error ``C h^3 y'''`` at constant steps).
ERROR_CONSTANT = 2.0 / 9.0

#: (t_end of a stepper call, bdf2's counters by then), filled by watch_bdf2
_LOG: list[tuple[float, dict[str, Any]]] = []


def _steps_by(t: float) -> int:
    """bdf2's accepted steps by the stepper call that ended at ``t`` (or the last before it)."""
    inside = [info["steps"] for t_end, info in _LOG if t_end <= t + 1e-9]
    return int(inside[-1]) if inside else 0


def _detrended(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` less its cubic trend in ``t``."""
    tc = t - t.mean()
    return v - np.polyval(np.polyfit(tc, v, 3), tc)


def measure(nx: int, solver: str = "bdf2") -> dict[str, Any]:
    """One run's toe, bulk oscillation and (bdf2's) steps in the window (module docstring)."""
    _LOG.clear()
    settings = {
        "numerics.nx": nx,
        "numerics.t_end": T_TO,
        "output.interval": OUTPUT_INTERVAL,
        "numerics.solver": solver,
    }
    scene = load_scene("lead-beads", settings)
    data = run(scene, progress=False)
    rtol, atol, delta = scene.numerics.rtol, scene.numerics.atol, scene.material.jump_length
    t_all, x = data.t.values, data.x.values
    inside = (t_all >= T_FROM - 1e-9) & (t_all <= T_TO + 1e-9)
    t, h = t_all[inside], data.height.values[inside]
    dx = float(x[1] - x[0])
    right = np.nonzero(x > 0.5 * (x[0] + x[-1]))[0]
    toe = np.array([x[right][np.nonzero(row[right] > delta)[0].min()] for row in h])
    v_toe = float(np.polyfit(t, toe, 1)[0])
    f_fill = abs(v_toe) / dx
    k = int(np.argmin(np.abs(x - X_BULK)))
    rate = _detrended(t, np.gradient(h[:, k], t))
    spectrum = np.abs(np.fft.rfft(rate * np.hanning(rate.size)))
    freqs = np.fft.rfftfreq(rate.size, OUTPUT_INTERVAL)
    f_peak = float(freqs[1 + int(np.argmax(spectrum[1:]))])
    amplitude = float(np.sqrt(2.0) * _detrended(t, h[:, k]).std())
    scale = atol + rtol * float(np.abs(h[:, k]).mean())
    steps = _steps_by(T_TO) - _steps_by(T_FROM)
    h_step = (T_TO - T_FROM) / steps if steps else math.nan
    return {
        "nx": nx,
        "dx": dx,
        "v_toe": v_toe,
        "f_fill": f_fill,
        "f_peak": f_peak,
        "amplitude": amplitude,
        "units": amplitude / scale,
        "steps": steps,
        "per_period": steps / ((T_TO - T_FROM) * f_fill),
        "bulk_error": ERROR_CONSTANT * amplitude * (2.0 * np.pi * f_fill * h_step) ** 3 / scale,
        "t": t,
        "rate": rate,
        "toe": float(toe.mean()),
    }


def table(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        f"lead-beads, bdf2, from t = {T_FROM:g} to {T_TO:g} s; the bulk cell at x = {X_BULK * 100:g} cm, "
        f"2 cm inside the right rim's toe (at {rows[0]['toe'] * 100:.2f} cm at nx {rows[0]['nx']}):",
        "",
        "| nx | toe speed (mm/s) | filling frequency (Hz) | bulk dh/dt's peak / filling | bulk amplitude (m) | "
        "in tolerance units | steps | steps a filling | bulk's BDF2 error at the mean step (units) | "
        "persistent-bdf: peak / filling, amplitude (m) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        other = row["persistent-bdf"]
        lines.append(
            f"| {row['nx']} | {abs(row['v_toe']) * 1e3:.4f} | {row['f_fill']:.3f} | "
            f"{row['f_peak'] / row['f_fill']:.2f} | "
            f"{row['amplitude']:.2e} | {row['units']:.2f} | {row['steps']} | {row['per_period']:.1f} | "
            f"{row['bulk_error']:.3f} | {other['f_peak'] / other['f_fill']:.2f}, {other['amplitude']:.2e} |"
        )
    grow = [f"{b['amplitude'] / a['amplitude']:.2f}" for a, b in itertools.pairwise(rows)]
    steps = [f"{b['steps'] / a['steps']:.2f}" for a, b in itertools.pairwise(rows)]
    lines += [
        "",
        f"The bulk amplitude a doubling: x{', x'.join(grow)}; the window's steps a doubling: x{', x'.join(steps)}.",
    ]
    return lines


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(7.5, 1.9 * len(rows)), sharex=True)
    for ax, row in zip(axes, rows, strict=True):
        ax.plot(row["t"], row["rate"] * 1e6, lw=0.8)
        period = 1.0 / row["f_fill"]
        for tick in np.arange(T_FROM, T_TO, period):
            ax.axvline(tick, color="0.85", lw=0.5, zorder=0)
        ax.set_ylabel("dh/dt - trend\n(um/s)")
        ax.set_title(
            f"nx = {row['nx']}: filling period dx / |v_toe| = {period:.2f} s (grey lines), {row['steps']} bdf2 steps",
            fontsize=9,
        )
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(
        f"lead-beads: dh/dt at x = {X_BULK * 100:g} cm (2 cm inside the toe), its cubic trend taken off", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="the table into docs/performance.md, and the figure")
    args = parser.parse_args()
    watch_bdf2({}, _LOG)
    rows = []
    for nx in NXS:
        rows.append(measure(nx))
        rows[-1]["persistent-bdf"] = measure(nx, "persistent-bdf")  # an independent integrator, its own steps
        print(f"nx {nx}: {rows[-1]['steps']} steps in the window", flush=True)
    text = "\n".join(
        [f"`python experiments/toe_sawtooth.py` at {measured_at()} (counters and spectra, exact).", "", *table(rows)]
    )
    print(text)
    if args.write:
        write_between_markers(DOC, BEGIN, END, text)
        figure(rows, FIGURE)
        print(f"wrote {FIGURE}")


if __name__ == "__main__":
    main()

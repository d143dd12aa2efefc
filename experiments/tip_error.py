"""What sets bdf2's step as the grid is refined: the cell that dominates the local error, and where its miss goes.

issue 13 asks each doubling of the cells to cost at most 2.5 times the previous; the steps of a run grow
by 1.38, 1.33 and 1.26 a doubling from nx = 200 to 1600 on lead-beads (docs/performance.md).  This
script samples, every ``--every`` seconds of simulated time from 20 s to ``--t-end``, the local error of
bdf2's last accepted step (``d = C (z - z_pred)``, scaled cell by cell by ``atol + rtol max(|y|, |z|)``,
the error norm's weights), and reports per nx the medians over the samples of:

* the largest cell's share of the height field's volume norm (``|w_k| / sum |w|``), its height and its
  error in tolerance units ``|w_k|`` (Newton's first correction there is about ``|w_k| / C``, 4.5 ``|w_k|``
  at constant steps, and Newton's stop asks it below one unit in every cell);
* how much of that cell's error its neighbours give back (``|sum_{|i-k|<=2} w_i| / |w_k|``: 0 for an
  error that only moves volume to the next cell, 1 for one whose counterpart lies far away);
* the transport norm of the height error (the running sum of ``w`` from either side, the volume that must
  move times the distance, :func:`transport`) over its volume norm: small for an error that moves volume
  by a cell, 1 for an error of one sign.

    python experiments/tip_error.py [--write]   # about 2 minutes: lead-beads and glass-beads

Sampling is py-pde's output interval, which does not change bdf2's steps (they do not depend on where the
loop is interrupted, docs/model.md "Time stepping").  The counts do not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from heapflow import load_scene, run

sys.path.insert(0, str(Path(__file__).parent))
from _bdf2_watch import watch_bdf2
from _docs import measured_at, write_between_markers

DOC = Path(__file__).parent.parent / "docs" / "performance.md"
#: scene: (its grids, the sampling interval and the last sample, s of simulated time, before its steady state)
SCENES = {
    "lead-beads": ((200, 400, 800, 1600), 10.0, 1100.0),
    "glass-beads": ((200, 400, 800), 2.0, 150.0),
}
BEGIN = "<!-- tip_error: begin (written by experiments/tip_error.py --write) -->"
END = "<!-- tip_error: end -->"

#: (t_end of a stepper call, the fields interleaved, the last accepted step's local error, the state before it,
#: the state after)
_SAMPLES: list[tuple[float, int, np.ndarray, np.ndarray, np.ndarray]] = []


def _sample(t_end: float, live: dict[str, Any]) -> None:
    """After a bdf2 stepper call the workspace's ``d`` is the local error of its last accepted step."""
    nf = live["work"].shape[0]  # the workspace's state in the model's layout (nf, n)
    _SAMPLES.append((t_end, nf, live["d"].copy(), live["y1"].copy(), live["y"].copy()))


def transport(w: np.ndarray) -> float:
    """``sum_k (|C_k| + |C_n - C_k|) / n^2``, ``C_k`` the running sum of ``w`` to cell ``k``: ``mean |w|`` for
    ``w`` of one sign, about ``2 |w_k| / n^2`` for a pair ``+w_k, -w_k`` of neighbours."""
    run_sum = np.cumsum(w)
    return float((np.abs(run_sum) + np.abs(run_sum[-1] - run_sum)).sum() / w.size**2)


def sample_row(scene_name: str, nx: int, every: float, t_end: float) -> dict[str, float]:
    """The medians of the tip measures over the samples of one run (docstring of this module)."""
    _SAMPLES.clear()
    scene = load_scene(scene_name, {"numerics.nx": nx, "numerics.t_end": t_end, "output.interval": every})
    rtol, atol = scene.numerics.rtol, scene.numerics.atol
    run(scene, progress=False)
    share, height, units, kept, ratio = [], [], [], [], []
    for t, nf, d, y, z in _SAMPLES:
        if t < 20.0:
            continue
        scale = atol + rtol * np.maximum(np.abs(y), np.abs(z))
        w = (d / scale)[::nf]  # the height field
        total = np.abs(w).sum()
        if not total > 0.0:
            continue
        k = int(np.argmax(np.abs(w)))
        share.append(abs(w[k]) / total)
        height.append(float(z[::nf][k]))
        units.append(abs(w[k]))
        near = w[max(0, k - 2) : k + 3].sum()
        kept.append(abs(near) / abs(w[k]))
        ratio.append(transport(w) / (total / w.size))
    return {
        "samples": len(share),
        "share": statistics.median(share),
        "height": statistics.median(height),
        "units": statistics.median(units),
        "kept": statistics.median(kept),
        "ratio": statistics.median(ratio),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    watch_bdf2({}, on_call=_sample)
    lines = [
        f"`python experiments/tip_error.py` at {measured_at()}: the height field's local error of bdf2's last "
        "accepted step, sampled from 20 s to before the steady state, medians over the samples.",
    ]
    for scene_name, (nxs, every, t_end) in SCENES.items():
        run(load_scene(scene_name, {"numerics.t_end": 1.0}), progress=False)  # compile (or load the cache) first
        lines += [
            "",
            f"{scene_name}, every {every:g} s to t = {t_end:g} s:",
            "",
            "| nx | samples | largest cell's share of the volume norm | its height (m) | its error (tolerance units) "
            "| given back within 2 cells | transport / volume norm |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for nx in nxs:
            row = sample_row(scene_name, nx, every, t_end)
            lines.append(
                f"| {nx} | {row['samples']} | {row['share']:.2f} | {row['height']:.1e} | {row['units']:.0f} "
                f"| {row['kept']:.2f} | {row['ratio']:.2f} |"
            )
            print(lines[-1], flush=True)
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_between_markers(DOC, BEGIN, END, text)


if __name__ == "__main__":
    main()

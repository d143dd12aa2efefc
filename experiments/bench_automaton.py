"""Benchmark: the compiled automaton, in grains/s and jumps/s, beside the same rules interpreted.

The interpreted side runs the kernel's own Python source (``pour.py_func``) on
fewer grains from the same state; both are timed in one run, warm, best of 3.

    python experiments/bench_automaton.py
"""

from __future__ import annotations

import time

from heapflow import load_scene
from heapflow.engines.automaton import Automaton, pour

CASES = {
    "side pour, open edge, Z0 = u (a long run down the slope)": {
        "source.position": "side",
        "cell.boundary": "open",
        "source.drop_height": 1.08e-3,
    },
    "centre pour, walls, Z0 = 5 cm (lead-beads)": {},
    "glass-beads (side pour, 800 columns)": None,
}


def rate(auto: Automaton, grains: int, compiled: bool) -> tuple[float, float]:
    best = (0.0, 0.0)
    for _ in range(3):
        heights, rng, counts = auto.heights.copy(), auto.rng.copy(), auto.counts.copy()
        fn = pour if compiled else pour.py_func
        started = time.perf_counter()
        fn(heights, grains, rng, auto.params, counts)
        wall = time.perf_counter() - started
        best = max(best, (grains / wall, (counts[1] - auto.counts[1]) / wall))
    return best


def main() -> None:
    print(f"{'case':<58} {'grains/s':>10} {'jumps/s':>10} {'jumps/grain':>11} {'vs Python':>9}")
    for label, overrides in CASES.items():
        scene = (
            load_scene("glass-beads", {"engine": "automaton"})
            if overrides is None
            else load_scene("lead-beads", {"engine": "automaton", **overrides})
        )
        auto = Automaton.from_scene(scene)
        auto.pour(100_000)  # compile and build a heap first
        grains_s, jumps_s = rate(auto, 2_000_000, compiled=True)
        py_grains_s, _ = rate(auto, 2_000, compiled=False)
        print(
            f"{label:<58} {grains_s:>10.3g} {jumps_s:>10.3g} {jumps_s / grains_s:>11.1f} "
            f"{grains_s / py_grains_s:>8.0f}x"
        )


if __name__ == "__main__":
    main()

"""Benchmark: a 100-member steady sweep over source.drop_height on 2 local workers, end to end.

Times the command a user types, in a fresh interpreter (subprocess: imports, the LocalCluster's
start, the workers' imports and kernel loading, the members, the file written), three times,
and compares three members of the file with single :func:`heapflow.translating_state` calls
(the largest difference over the relief of the shape, and the speed against W / width).

    python experiments/bench_sweep_steady.py [--count 100] [--workers 2] [--repeat 3]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr

from heapflow import load_scene, translating_state


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    vary = f"source.drop_height=0.01:0.14:{args.count}"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "s.nc"
        command = [sys.executable, "-m", "heapflow", "sweep", "lead-beads", "--vary", vary, "--steady"]
        command += ["--workers", str(args.workers), "-o", str(out), "--quiet", "--overwrite"]
        print("$ heapflow " + " ".join(command[3:]))
        walls = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            subprocess.run(command, check=True)
            walls.append(time.perf_counter() - t0)
        print("wall time (subprocess, end to end): " + ", ".join(f"{w:.2f} s" for w in walls))
        with xr.open_dataset(out) as ds:
            ds = ds.load()
    done = int((ds["status"] == 1).sum())
    wall = ds["member_wall_time"].values
    print(
        f"members: {done} of {ds.sizes['source_drop_height']} done; member wall time on the workers "
        f"{np.sum(wall):.2f} s in all, median {np.median(wall) * 1e3:.1f} ms, max {np.max(wall) * 1e3:.0f} ms"
    )
    continued = sum("previous member's state" in str(s) for s in ds["stop_reason"].values)
    print(f"members started from their neighbour's state: {continued}")
    print(f"{'Z0 (m)':>8} {'shape diff / relief':>20} {'speed rel diff':>15} {'iterations sweep/single':>24}")
    for i in (0, ds.sizes["source_drop_height"] // 2, ds.sizes["source_drop_height"] - 1):
        member = ds.isel(source_drop_height=i)
        z0 = float(member["source_drop_height"])
        scene = load_scene("lead-beads", {"source.drop_height": z0})
        single = translating_state(scene)
        shape = single["steady_shape"].values
        diff = float(np.max(np.abs(member["steady_shape"].values - shape)) / np.ptp(shape))
        speed = float(member["translation_speed"])
        expected = scene.source.flux / scene.cell.width
        its = f"{int(member['fixed_point_iterations'])}/{int(single['fixed_point_iterations'])}"
        print(f"{z0:>8.4f} {diff:>20.2e} {abs(speed - expected) / expected:>15.2e} {its:>24}")


if __name__ == "__main__":
    main()

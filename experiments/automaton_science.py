"""The automaton beside the continuum: the angle of repose against r, and the steady shape.

1. Angle of repose against r at fixed u and delta (side pour, open edge, Z0 = u, so
   that the grains arrive at the top of the heap): the stationary slope of the
   automaton, measured by least squares over the middle 80 % of the columns and
   averaged over the last snapshots, beside the continuum theta_c = (1-r)u/(r delta).
   On the lattice the slope locks to rational values (a devil's staircase).
2. The automaton's co-moving steady shape (closed cell, centre pour) beside the
   continuum's analytic steady profile for the same r, u, delta and Z0.

Writes automaton_staircase.nc / .png and automaton_shape.nc / .png next to this
script (or into --out), prints the plateaus it finds, and writes them as the
staircase table of docs/model.md, between its marker comments (only when the
outputs go to experiments/, the data the doc cites).  The table is made from the
data by `plateau_rows`, never typed; tests/test_docs_tables.py checks that the
doc's table and automaton_staircase.nc agree row by row.  A rerun writes the same
bytes (no time stamps, no --out path in the attributes; see _figures.py).

    python experiments/automaton_science.py [--points 161] [--out experiments]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _docs
import numpy as np
import xarray as xr
from _figures import DPI, command, pyplot

from heapflow import load_scene, run, steady_profile
from heapflow.engines.automaton import Automaton


def stationary_slope(r: float, u: float, delta: float, columns: int, grains: int) -> float:
    scene = load_scene(
        "lead-beads",
        {
            "engine": "automaton",
            "material.restitution": r,
            "material.trap_energy": u,
            "material.jump_length": delta,
            "cell.width": columns * delta,
            "source.position": "side",
            "cell.boundary": "open",
            "source.drop_height": u,
        },
    )
    return Automaton.from_scene(scene).stationary_slope(grains, delta)


def staircase(points: int, out: Path) -> xr.Dataset:
    u, delta, columns = 1.08e-3, 2e-3, 120
    rs = np.linspace(0.1, 0.9, points)
    slopes = np.array([stationary_slope(r, u, delta, columns, grains=60 * columns * columns) for r in rs])
    ds = xr.Dataset(
        {
            "automaton_slope": (
                "restitution",
                slopes,
                {"units": "1", "long_name": "stationary slope of the automaton"},
            ),
            "theta_c": (
                "restitution",
                (1 - rs) * u / (rs * delta),
                {"units": "1", "long_name": "continuum angle of repose (1-r)u/(r delta)"},
            ),
        },
        coords={"restitution": ("restitution", rs, {"units": "1", "long_name": "restitution coefficient r"})},
        attrs={
            "trap_energy_m": u,
            "jump_length_m": delta,
            "columns": columns,
            "setup": "side pour at Z0 = u, open edge; slope fitted over the middle 80 % of the columns",
            "command": command(),
        },
    )
    ds.to_netcdf(out / "automaton_staircase.nc")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    ax.plot(rs, slopes, ".", ms=3, label="automaton (stationary slope)")
    ax.plot(rs, ds["theta_c"], "-", label=r"continuum $\theta_c=(1-r)u/(r\delta)$")
    ax.set_xlabel("restitution r")
    ax.set_ylabel("angle of repose (slope)")
    ax.set_yscale("log")
    ax.set_title(
        f"Angle of repose on the lattice: a devil's staircase\n(u = {u * 1e3:g} mm, delta = {delta * 1e3:g} mm)"
    )
    ax.legend()
    fig.savefig(out / "automaton_staircase.png", dpi=DPI)
    plt.close(fig)
    return ds


def shape(out: Path, z0: float) -> xr.Dataset:
    scene = load_scene(
        "lead-beads",
        {
            "engine": "automaton",
            "source.drop_height": z0,
            "automaton.grains": 400_000,
            "automaton.snapshot_every": 4000,
        },
    )
    ds = run(scene)
    analytic = steady_profile(load_scene("lead-beads", {"numerics.nx": 100, "source.drop_height": z0}))
    comparison = xr.Dataset(
        {
            "automaton_shape": ("x", ds["steady_shape"].values, {"units": "m", "long_name": "automaton steady shape"}),
            "continuum_shape": (
                "x",
                (analytic["height"] - analytic["height"].mean()).values,
                {"units": "m", "long_name": "continuum analytic steady shape"},
            ),
        },
        coords={"x": ("x", ds["x"].values, {"units": "m", "long_name": "position across the cell"})},
        attrs={"drop_height_m": z0, "scene": scene.to_toml(), "command": command()},
    )
    comparison.to_netcdf(out / f"automaton_shape_z0_{z0 * 100:g}cm.nc")
    return comparison


#: one plateau: the consecutive r whose slopes lie within PLATEAU_TOLERANCE of its first (the fits'
#: scatter on a plateau is below 1e-4; neighbouring plateaus differ by more than 2e-3)
PLATEAU_TOLERANCE = 1e-3
DOC = Path(__file__).resolve().parent.parent / "docs" / "model.md"
TABLE_BEGIN = "<!-- staircase table: written by experiments/automaton_science.py from automaton_staircase.nc -->"
TABLE_END = "<!-- staircase table: end -->"


def plateau_rows(ds: xr.Dataset) -> list[tuple[float, float, float, float, float]]:
    """The plateaus of the staircase: (first r, last r, slope at the first r, theta_c at both ends)."""
    rs, slopes, theta = (ds[name].values for name in ("restitution", "automaton_slope", "theta_c"))
    rows, start = [], 0
    for i in range(1, len(rs) + 1):
        if i == len(rs) or abs(slopes[i] - slopes[start]) > PLATEAU_TOLERANCE:
            rows.append(
                (float(rs[start]), float(rs[i - 1]), float(slopes[start]), float(theta[start]), float(theta[i - 1]))
            )
            start = i
    return rows


def staircase_table(ds: xr.Dataset) -> str:
    """The markdown table of the plateaus, as docs/model.md shows it."""
    lines = ["| r | lattice slope | continuum theta_c over that range |", "| --- | ---: | --- |"]
    for r0, r1, slope, t0, t1 in plateau_rows(ds):
        rr = f"{r0:.3f}" if r0 == r1 else f"{r0:.3f} - {r1:.3f}"
        tt = f"{t0:.3f}" if r0 == r1 else f"{t0:.3f} - {t1:.3f}"
        lines.append(f"| {rr} | {slope:.3f} | {tt} |")
    return "\n".join(lines)


def write_between_markers(text: str, begin: str, end: str, doc: Path = DOC) -> None:
    """The table into ``doc`` between its markers (:func:`_docs.write_between_markers`)."""
    _docs.write_between_markers(doc, begin, end, text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=161)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args()
    ds = staircase(args.points, args.out)
    table = staircase_table(ds)
    print(table)
    if args.out.resolve() == Path(__file__).resolve().parent:
        write_between_markers(table, TABLE_BEGIN, TABLE_END)
        print(f"wrote the staircase table into {DOC}")
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=False, layout="constrained")
    for ax, z0 in zip(axes, (1.08e-3, 0.05), strict=True):
        comp = shape(args.out, z0)
        ax.plot(comp["x"] * 100, comp["automaton_shape"] * 100, ".", ms=3, label="automaton")
        ax.plot(comp["x"] * 100, comp["continuum_shape"] * 100, "-", label="continuum (analytic)")
        ax.set_title(f"Steady shape, automaton and continuum\nr = 0.5, u = 1.08 mm, delta = 2 mm, Z0 = {z0 * 100:g} cm")
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("h - mean (cm)")
        ax.legend()
        dev = float(
            np.abs(comp["automaton_shape"] - comp["continuum_shape"]).max() / np.ptp(comp["continuum_shape"].values)
        )
        print(
            f"shape Z0 = {z0 * 100:g} cm: automaton relief {np.ptp(comp['automaton_shape'].values) * 100:.2f} cm, "
            f"continuum relief {np.ptp(comp['continuum_shape'].values) * 100:.2f} cm, max difference / relief {dev:.2f}"
        )
    fig.savefig(args.out / "automaton_shape.png", dpi=DPI)
    plt.close(fig)


if __name__ == "__main__":
    main()

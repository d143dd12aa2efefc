"""The automaton's slope as its height step shrinks: the lattice staircase approaches the continuum's theta_c.

A grain adds ``a = height_step * delta`` to its column (``automaton.height_step``; 1 is the
paper's square grain).  The rule ``e' = r (e + h_c - h_c')`` does not depend on a, and on a
uniform slope s the energy still tends to ``e* = r s delta / (1 - r)``, which reaches u exactly
at ``s = theta_c = (1 - r) u / (r delta)``.  The lattice can only hold slopes made of whole
steps: a uniform drop of k steps per column is stationary when ``k a >= theta_c delta``, so the
smallest uniform stationary slope is ``ceil(theta_c delta / a) a / delta``, less than one step
per column (``a / delta``) above theta_c.  The lattice slope therefore tends to theta_c as
a -> 0 at fixed delta, at most linearly in ``a / delta``; this script measures how.

1. Slope against height_step for r = 0.3, 0.5, 0.7, 0.9 (side pour at Z0 = u, open edge,
   60 columns, u = 1.08 mm, delta = 2 mm; slope fitted over the middle 80 % of the columns,
   averaged over 20 late profiles), beside theta_c.
2. The steady co-moving shape (lead beads: closed cell, centre pour, r = 0.5, Z0 = u) for a
   few height steps, beside the continuum's analytic steady profile and beside the tent of
   slope theta_c (straight flanks, the shape the lattice rule tends to).

Writes automaton_height_step.nc / .png and automaton_height_step_shape.nc next to this script
(or into --out), and, when the outputs go to experiments/, the measured trend into docs/model.md
between its marker comments (never typed).  A rerun writes the same bytes.

    python experiments/automaton_height_step.py [--out experiments]
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

import numpy as np
import xarray as xr
from _figures import DPI, command, pyplot
from automaton_science import write_between_markers

from heapflow import load_scene, run, steady_profile
from heapflow.engines.automaton import Automaton

U, DELTA, COLUMNS = 1.08e-3, 2e-3, 60
RESTITUTIONS = np.array([0.3, 0.5, 0.7, 0.9])
STEPS = 1.0 / 2.0 ** np.arange(7)  # 1 .. 1/64
SHAPE_STEPS = np.array([1.0, 0.25, 1.0 / 16])
TREND_BEGIN = "<!-- height step trend: written by experiments/automaton_height_step.py -->"
TREND_END = "<!-- height step trend: end -->"


def stationary_slope(r: float, height_step: float) -> float:
    """The stationary slope of a side-poured open heap (Z0 = u), fitted over the middle 80 %."""
    scene = load_scene(
        "lead-beads",
        {
            "engine": "automaton",
            "material.restitution": r,
            "material.trap_energy": U,
            "material.jump_length": DELTA,
            "cell.width": COLUMNS * DELTA,
            "source.position": "side",
            "cell.boundary": "open",
            "source.drop_height": U,
            "automaton.height_step": float(height_step),
        },
    )
    return Automaton.from_scene(scene).stationary_slope(round(20 * COLUMNS * COLUMNS / height_step), DELTA)


def slopes() -> xr.Dataset:
    measured = np.array([[stationary_slope(r, a) for a in STEPS] for r in RESTITUTIONS])
    theta = (1 - RESTITUTIONS) * U / (RESTITUTIONS * DELTA)
    return xr.Dataset(
        {
            "automaton_slope": (
                ("restitution", "height_step"),
                measured,
                {"units": "1", "long_name": "stationary slope of the automaton"},
            ),
            "theta_c": (
                "restitution",
                theta,
                {"units": "1", "long_name": "continuum angle of repose (1-r)u/(r delta)"},
            ),
            "uniform_bound": (
                ("restitution", "height_step"),
                np.ceil(theta[:, None] / STEPS[None, :] - 1e-12) * STEPS[None, :],
                {"units": "1", "long_name": "smallest uniform stationary slope ceil(theta_c delta / a) a / delta"},
            ),
        },
        coords={
            "restitution": ("restitution", RESTITUTIONS, {"units": "1", "long_name": "restitution coefficient r"}),
            "height_step": ("height_step", STEPS, {"units": "1", "long_name": "grain height over jump length a/delta"}),
        },
        attrs={
            "trap_energy_m": U,
            "jump_length_m": DELTA,
            "columns": COLUMNS,
            "setup": "side pour at Z0 = u, open edge; slope fitted over the middle 80 % of the columns",
            "command": command(),
        },
    )


def shapes() -> xr.Dataset:
    profiles = []
    for a in SHAPE_STEPS:
        scene = load_scene(
            "lead-beads",
            {
                "engine": "automaton",
                "source.drop_height": U,
                "automaton.height_step": float(a),
                "automaton.grains": round(400_000 / a),
                "automaton.snapshot_every": round(4000 / a),
            },
        )
        ds = run(scene)
        profiles.append(ds["steady_shape"].values)
        x = ds["x"].values
    analytic = steady_profile(load_scene("lead-beads", {"numerics.nx": 100, "source.drop_height": U}))
    continuum = (analytic["height"] - analytic["height"].mean()).values
    scene = load_scene("lead-beads")
    m = scene.material
    theta = (1 - m.restitution) * m.trap_energy / (m.restitution * m.jump_length)
    tent = -theta * np.abs(x - 0.5 * scene.cell.width)
    return xr.Dataset(
        {
            "automaton_shape": (
                ("height_step", "x"),
                np.array(profiles),
                {"units": "m", "long_name": "automaton steady shape"},
            ),
            "continuum_shape": ("x", continuum, {"units": "m", "long_name": "continuum analytic steady shape"}),
            "tent_shape": ("x", tent - tent.mean(), {"units": "m", "long_name": "straight flanks of slope theta_c"}),
        },
        coords={
            "height_step": ("height_step", SHAPE_STEPS, {"units": "1", "long_name": "grain height over jump length"}),
            "x": ("x", x, {"units": "m", "long_name": "position across the cell"}),
        },
        attrs={"scene": "lead-beads", "drop_height_m": U, "command": command()},
    )


def trend(data: xr.Dataset, shape: xr.Dataset) -> str:
    """The measured trend as docs/model.md shows it: a table of slopes, the rate, the shapes' misfit."""
    steps = data["height_step"].values
    head = " | ".join(f"a/delta = 1/{round(1 / a)}" if a < 1 else "a/delta = 1" for a in steps)
    lines = [f"| r | theta_c | {head} |", "| --- | ---: | " + " | ".join("---:" for _ in steps) + " |"]
    rates = []
    for i, r in enumerate(data["restitution"].values):
        theta = float(data["theta_c"][i])
        row = data["automaton_slope"][i].values
        lines.append(f"| {r:.1f} | {theta:.4f} | " + " | ".join(f"{s:.4f}" for s in row) + " |")
        excess = row - theta
        rates.append(np.polyfit(np.log(steps[1:]), np.log(np.maximum(excess[1:], 1e-12)), 1)[0])
    excess_in_steps = (data["automaton_slope"] - data["theta_c"]) / data["height_step"]

    def misfits(reference: str) -> str:
        relief = np.ptp(shape[reference].values)
        return ", ".join(
            f"{float(np.abs(shape['automaton_shape'][k] - shape[reference]).max() / relief):.2f} at a/delta = "
            + ("1" if a == 1 else f"1/{round(1 / a)}")
            for k, a in enumerate(shape["height_step"].values)
        )

    sentence = (
        f"Over a/delta = 1/2 .. 1/{round(1 / steps[-1])} the excess slope - theta_c falls as (a/delta)^p with "
        + ", ".join(f"p = {p:.2f} (r = {r:.1f})" for p, r in zip(rates, data["restitution"].values, strict=True))
        + f"; in steps per column, (slope - theta_c) / (a/delta) lies between {float(excess_in_steps.min()):.2f} "
        f"and {float(excess_in_steps.max()):.2f} (the uniform-slope bound is below 1).  The steady shape of the "
        "lead scene (r = 0.5, Z0 = u) differs, at most and over the reference's relief, from the tent of slope "
        f"theta_c by {misfits('tent_shape')}, and from the continuum's analytic steady profile by "
        f"{misfits('continuum_shape')}."
    )
    return "\n".join([*lines, "", textwrap.fill(sentence, 88, break_on_hyphens=False)])


def figure(data: xr.Dataset, shape: xr.Dataset, path: Path) -> None:
    plt = pyplot()
    fig, (ax, side) = plt.subplots(1, 2, figsize=(11, 5.8), layout="constrained")
    steps = data["height_step"].values
    for i, r in enumerate(data["restitution"].values):
        colour = f"C{i}"
        theta = float(data["theta_c"][i])
        ax.plot(steps, data["automaton_slope"][i] / theta, "o-", color=colour, label=f"r = {r:.1f}")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label=r"continuum $\theta_c$")
    ax.set_xscale("log", base=2)
    ax.set_xlabel(r"height step $a/\delta$")
    ax.set_ylabel(r"lattice slope / $\theta_c$")
    ax.set_title("Stationary slope against the height step\n(side pour, open edge, u = 1.08 mm, delta = 2 mm)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
    x = shape["x"].values * 100
    for k, a in enumerate(shape["height_step"].values):
        label = "a/delta = 1" if a == 1 else f"a/delta = 1/{round(1 / a)}"
        side.plot(x, shape["automaton_shape"][k] * 100, lw=1.2, color=f"C{k}", label=f"automaton, {label}")
    side.plot(x, shape["tent_shape"] * 100, ":", color="0.4", lw=1.4, label=r"flanks of slope $\theta_c$")
    side.plot(x, shape["continuum_shape"] * 100, "k--", lw=1.4, label="continuum (analytic)")
    side.set_xlabel("x (cm)")
    side.set_ylabel("h - mean (cm)")
    side.set_title("Steady shape, lead beads\n(r = 0.5, closed cell, centre pour, Z0 = u)")
    side.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args()
    data = slopes()
    data.to_netcdf(args.out / "automaton_height_step.nc")
    shape = shapes()
    shape.to_netcdf(args.out / "automaton_height_step_shape.nc")
    figure(data, shape, args.out / "automaton_height_step.png")
    text = trend(data, shape)
    print(text)
    if args.out.resolve() == Path(__file__).resolve().parent:
        write_between_markers(text, TREND_BEGIN, TREND_END)


if __name__ == "__main__":
    main()

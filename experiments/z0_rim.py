"""Where Z0 goes in the steady heap: only the rim's position carries it, and what that does to a fit of xi.

For lead beads (the built-in ``lead-beads`` scene) at Z0 = 1 .. 14 cm, with constant jumps
(beta = 0) and with the energy law ``delta(e) = delta_0 + beta max(e, 0)`` at a few beta (delta(u)
held at the scene's jump_length, as in jump_law_xi.py, so that theta_c and xi_+ stay those of the
constant-jump model), this script takes the steady profile (heapflow.steady_profile) and records

* the rim's position: the profile's maximum on one side (heapflow.analysis.fitting.detect_dip),
  refined by a parabola through the three grid points around it;
* the paper's form ``h = A - theta_c x - theta_c xi exp(-x/xi)`` fitted three ways:
  ``beyond``: heapflow.fit_profile, the points beyond the rim with x counted from the rim;
  ``h0``: the paper's route from h(0) = A - theta_c xi: the far-field line of the fit beyond the rim,
  continued to the source, stands A above it; with the dip filled, h(0) is the rim's height, and
  ``xi = (A - h_rim) / theta_c`` (close to rim + xi_beyond, by the form's geometry);
  ``filled``: the profile with its dip filled to the rim's height (a flat top out to the rim,
  ``max`` of h over the points farther out), every point from the source to the wall, x counted
  from the source, theta_c held at the model's: what a fit of a flat-topped heap from its centre
  takes in.  (With theta_c free as well, the form degenerates over the 10 cm half cell into a
  parabola, xi -> infinity; fitted to the profile with its dip, or to the points beyond the rim
  with x from the source, it gives xi anywhere from 0 to metres.)
* the fits of the rim against Z0: ``a + b ln Z0`` (constant jumps: b should be near xi_+) and,
  for the energy law, of the rim's excess over the constant-jump rim ``a + b Z0`` (b against
  beta / (1 - r), the stopping length of a grain whose jump is beta e).

Writes z0_rim.nc and z0_rim.png into --out and, with --write, the table between the z0_rim
markers of docs/paper-claims.md.  A Z0 whose first jump breaks the energy law's validity bound
(heapflow.model.validity) is kept and marked in the table.

    python experiments/z0_rim.py [--out experiments] [--write]
"""

from __future__ import annotations

import warnings
from pathlib import Path

import _docs
import numpy as np
import xarray as xr
from _figures import DPI, NX_LEAD, Z0_LEAD, command, parser, pyplot

from heapflow import fit_profile, load_scene, steady_profile
from heapflow.analysis.fitting import detect_dip, paper_form
from heapflow.model.validity import MAX_JUMP_FRACTION, ModelValidityWarning, first_jump, wall_distance

SCENE = "lead-beads"
BETAS = (0.0, 0.05, 0.1, 0.2)
DOC = Path(__file__).resolve().parent.parent / "docs" / "paper-claims.md"
BEGIN = "<!-- z0_rim: begin (written by python experiments/z0_rim.py --write) -->"
END = "<!-- z0_rim: end -->"
KINDS = ("beyond", "h0", "filled")


def one_side(ds: xr.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Height against distance on the side x > source (a centre pour is mirror-symmetric)."""
    d = ds["distance"].values
    keep = ds["x"].values >= float(ds["x"].values[np.argmin(d)])
    order = np.argsort(d[keep])
    return d[keep][order], ds["height"].values[keep][order]


def rim_position(d: np.ndarray, h: np.ndarray, coarse: float) -> float:
    """The maximum of h refined by a parabola through the grid point nearest ``coarse`` and its neighbours."""
    k = int(np.argmin(np.abs(d - coarse)))
    if coarse <= 0 or k == 0 or k == len(d) - 1:
        return coarse
    a, b, _ = np.polyfit(d[k - 1 : k + 2], h[k - 1 : k + 2], 2)
    return float(-b / (2 * a))


#: the xi tried by :func:`fit_filled` (m): 0.1 mm to 1 m, 2001 values evenly in log
XI_SCAN = np.geomspace(1e-4, 1.0, 2001)


def fit_filled(d: np.ndarray, h: np.ndarray, theta_c: float) -> tuple[float, float]:
    """xi and misfit (rms over the relief) of the paper's form fitted to ``h`` with x counted from the
    source and theta_c held: for each xi of :data:`XI_SCAN` the best A is the mean of
    ``h + theta_c (x + xi e^{-x/xi})``; NaN when the best xi is at the scan's end."""
    g = np.array([h - paper_form(d, 0.0, theta_c, xi) for xi in XI_SCAN])
    sse = np.sum((g - g.mean(axis=1, keepdims=True)) ** 2, axis=1)
    k = int(np.argmin(sse))
    misfit = float(np.sqrt(sse[k] / d.size) / np.ptp(h))
    return (float(XI_SCAN[k]) if 0 < k < XI_SCAN.size - 1 else np.nan), misfit


def sweep() -> xr.Dataset:
    base = load_scene(SCENE)
    delta, u = base.material.jump_length, base.material.trap_energy
    shape = (len(BETAS), len(Z0_LEAD))
    rim, ratio, misfit = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
    xi = {k: np.full(shape, np.nan) for k in KINDS}
    xi_plus = np.empty(len(BETAS))
    for i, beta in enumerate(BETAS):
        for j, z0 in enumerate(Z0_LEAD):
            law = {"material.jump_law": "energy", "material.jump_growth": beta} if beta else {}
            scene = load_scene(
                SCENE,
                {
                    **law,
                    "material.jump_length": delta - beta * u,
                    "source.drop_height": float(z0),
                    "numerics.nx": NX_LEAD,
                },
            )
            ratio[i, j] = first_jump(scene) / wall_distance(scene)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ModelValidityWarning)  # recorded in `ratio` instead
                ds = steady_profile(scene)
            xi_plus[i] = float(ds["xi_plus"])
            d, h = one_side(ds)
            rim[i, j] = rim_position(d, h, detect_dip(ds["height"])["dip_extent"])
            try:
                fit = fit_profile(ds["height"])
            except ValueError:  # the rim at the wall: no tail
                fit = None
            if fit is not None:
                xi["beyond"][i, j] = float(fit["xi"])
                # the paper's route: h(0) = A - theta_c xi, A the far-field line's value at the source
                theta, line = float(fit["theta_c"]), float(fit["amplitude"]) + float(fit["theta_c"] * fit["fit_origin"])
                xi["h0"][i, j] = (line - float(h.max())) / theta
            filled = np.maximum.accumulate(h[::-1])[::-1]
            xi["filled"][i, j], misfit[i, j] = fit_filled(d, filled, float(ds["theta_c"]))
    dims = ("jump_growth", "drop_height")
    out = xr.Dataset(
        {
            "rim": (
                dims,
                rim,
                {"units": "m", "long_name": "distance of the rim (the profile's maximum) from the source"},
            ),
            "first_jump_fraction": (
                dims,
                ratio,
                {"units": "1", "long_name": "first jump delta(Z0) over the distance from the source to the wall"},
            ),
            "misfit_filled": (
                dims,
                misfit,
                {"units": "1", "long_name": "rms residual over the relief of the fit of the filled profile"},
            ),
            "xi_plus": ("jump_growth", xi_plus, {"units": "m", "long_name": "far-field xi_+ = -delta(u) / lambda_+"}),
        },
        coords={
            "jump_growth": ("jump_growth", np.array(BETAS), {"units": "1", "long_name": "beta in delta(e)"}),
            "drop_height": ("drop_height", Z0_LEAD, {"units": "m", "long_name": "drop height Z0"}),
        },
    )
    words = {
        "beyond": "beyond the rim, x from the rim (heapflow.fit_profile)",
        "h0": "(A - h(0)) / theta_c of the dip filled, A the far-field line at the source (the paper's route)",
        "filled": "the dip filled to the rim's height, every point, x from the source, theta_c held",
    }
    for k in KINDS:
        out[f"xi_{k}"] = (dims, xi[k], {"units": "m", "long_name": f"fitted xi of the paper's form: {words[k]}"})
    out.attrs.update(
        scene=SCENE,
        restitution=float(base.material.restitution),
        held="delta(u) = delta_0 + beta u at the scene's jump_length",
        command=command().replace(" --write", ""),  # the same file with or without the docs update
    )
    return out


def rim_fits(data: xr.Dataset) -> dict[str, np.ndarray]:
    """Per beta: slope of the rim against ln Z0, slope of the rim's excess over the constant-jump rim
    (beta = 0, the first row) against Z0, and the rms of each line (m)."""
    z0 = data["drop_height"].values
    res: dict[str, list[float]] = {"log_slope": [], "log_rms": [], "lin_slope": [], "lin_rms": []}
    constant = data["rim"].isel(jump_growth=0).values
    for i in range(data.sizes["jump_growth"]):
        rim = data["rim"].isel(jump_growth=i).values
        for key, x, y in (("log", np.log(z0), rim), ("lin", z0, rim - constant)):
            p = np.polyfit(x, y, 1)
            res[f"{key}_slope"].append(float(p[0]))
            res[f"{key}_rms"].append(float(np.sqrt(np.mean((np.polyval(p, x) - y) ** 2))))
    return {k: np.array(v) for k, v in res.items()}


def xi_slope(z0: np.ndarray, xi: np.ndarray) -> float:
    ok = np.isfinite(xi)
    return float(np.polyfit(z0[ok], xi[ok], 1)[0]) if ok.sum() >= 2 else np.nan


def cm_range(v: np.ndarray) -> str:
    ok = v[np.isfinite(v)]
    return f"{ok.min() * 100:.2f} .. {ok.max() * 100:.2f}" if ok.size else "-"


def table(data: xr.Dataset) -> str:
    fits = rim_fits(data)
    r = float(data.attrs["restitution"])
    z0 = data["drop_height"].values
    lines = [
        f"Lead beads (`{SCENE}`, r = {r:g}), Z0 = {z0.min() * 100:g} .. {z0.max() * 100:g} cm, "
        f"nx = {NX_LEAD}; xi_+ = {float(data['xi_plus'][0]) * 100:.3f} cm at every beta (delta(u) held).",
        "",
        "| beta | rim at (cm) | d rim / d ln Z0 (cm), rms (cm) | rim's excess over beta = 0: d / d Z0, rms (cm) "
        "| beta / (1 - r) | xi beyond the rim (cm), d xi / d Z0 "
        "| xi = (A - h(0)) / theta_c, dip filled (cm), d xi / d Z0 "
        "| xi of the dip filled, fitted from the source (cm), d xi / d Z0 | its misfit "
        "| Z0 above the validity bound |",
        "| ---: | --- | --- | --- | ---: | --- | --- | --- | --- | --- |",
    ]
    for i, beta in enumerate(data["jump_growth"].values):
        cells = [f"{beta:g}", cm_range(data["rim"].isel(jump_growth=i).values)]
        cells.append(f"{fits['log_slope'][i] * 100:.3f}, {fits['log_rms'][i] * 100:.2f}")
        cells.append(f"{fits['lin_slope'][i]:.3f}, {fits['lin_rms'][i] * 100:.2f}" if beta else "-")
        cells.append(f"{beta / (1 - r):.3f}")
        for k in KINDS:
            v = data[f"xi_{k}"].isel(jump_growth=i).values
            n = int(np.isfinite(v).sum())
            cells.append(f"{cm_range(v)}, {xi_slope(z0, v):+.4f}" + ("" if n == v.size else f" ({n}/{v.size} fitted)"))
        fitted = np.isfinite(data["xi_filled"].isel(jump_growth=i).values)
        misfits = data["misfit_filled"].isel(jump_growth=i).values[fitted]
        cells.append(f"{100 * misfits.min():.0f} .. {100 * misfits.max():.0f} % of the relief")
        over = z0[data["first_jump_fraction"].isel(jump_growth=i).values > MAX_JUMP_FRACTION]
        cells.append(f"{over.min() * 100:g} .. {over.max() * 100:g} cm" if over.size else "none")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_doc(text: str, doc: Path = DOC) -> None:
    """The table into ``doc`` between its markers (:func:`_docs.write_between_markers`)."""
    _docs.write_between_markers(doc, BEGIN, END, text)


def figure(data: xr.Dataset, path: Path) -> None:
    from matplotlib.lines import Line2D

    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.4), layout="constrained")
    z0 = data["drop_height"].values * 100
    r = float(data.attrs["restitution"])
    for i, beta in enumerate(data["jump_growth"].values):
        colour = f"C{i}"
        label = "constant jumps" if beta == 0 else f"energy law, β = {beta:g}"
        rim = data["rim"].isel(jump_growth=i).values * 100
        left.plot(z0, rim, "o", ms=4, color=colour, label=label)
        if beta == 0:
            p = np.polyfit(np.log(z0), rim, 1)
            left.plot(z0, np.polyval(p, np.log(z0)), "-", color=colour, lw=1, label=f"{p[0]:.2f} cm × ln Z₀ + const")
            constant = rim
        else:
            p = np.polyfit(z0, rim - constant, 1)
            left.plot(
                z0,
                constant + np.polyval(p, z0),
                "-",
                color=colour,
                lw=1,
                label=f"β = 0 curve + {p[0] / (beta / (1 - r)):.2f} β Z₀/(1-r)",
            )
        beyond = data["xi_beyond"].isel(jump_growth=i).values * 100
        via_h0 = data["xi_h0"].isel(jump_growth=i).values * 100
        right.plot(z0, beyond, "o-", ms=4, color=colour)
        right.plot(z0, via_h0, "s--", ms=4, mfc="none", color=colour)
    left.axhline(wall_distance(load_scene(SCENE)) * 100, color="0.5", ls=":", lw=1)
    left.text(z0.min(), wall_distance(load_scene(SCENE)) * 100, " wall", va="bottom", color="0.4")
    left.set_xlabel("drop height Z₀ (cm)")
    left.set_ylabel("rim's distance from the source (cm)")
    left.set_title("Only the rim moves with Z₀")
    left.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False, fontsize=9)
    right.set_xlabel("drop height Z₀ (cm)")
    right.set_ylabel("ξ of the paper's form (cm)")
    right.set_title("ξ from the tail alone, or from h(0) of the filled heap")
    styles = [
        Line2D([], [], color="0.3", marker="o", ms=4, label="fitted to the tail beyond the rim (x from the rim)"),
        Line2D(
            [], [], color="0.3", marker="s", ms=4, mfc="none", ls="--", label="(A − h(0)) / θc, dip filled to the rim"
        ),
    ]
    right.legend(
        handles=styles, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False, title="colours as left"
    )
    fig.suptitle("Lead beads: where the drop height Z₀ enters the steady heap")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--write", action="store_true", help=f"update the table in {DOC.name}")
    args = p.parse_args()
    data = sweep()
    data.to_netcdf(args.out / "z0_rim.nc")
    figure(data, args.out / "z0_rim.png")
    text = table(data)
    print(text)
    if args.write:
        write_doc(text)


if __name__ == "__main__":
    main()

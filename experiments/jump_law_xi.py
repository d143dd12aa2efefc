"""Beyond the paper: what a jump length growing with the energy does to xi against Z0.

The paper's closing argument has the jump shrink with the energy (delta_n proportional to e_n).
With ``material.jump_law = "energy"``, delta(e) = delta_0 + beta max(e, 0) (heapflow.EnergyJumpModel,
solved numerically).  To change nothing but the energy dependence, delta_0 = delta - beta u keeps the
jump of a grain at the trap energy, delta(u), at the scene's delta: theta_c, the eigenvalues and
xi_+ of the far field are then those of the constant-jump model, and only the jumps of the
faster grains near the source are longer.  Each profile is fitted with the paper's form beyond its
dip (heapflow.fit_profile), as in Figs. 1 to 3; a profile whose rim reaches the wall has no tail
to fit and is stored as NaN.

Writes jump_law_xi.png and jump_law_xi.nc (xi, theta_c, the dip's extent against Z0 and beta,
lead and glass) into --out, prints the fitted d xi / d Z0 for every beta, and (with the outputs in
experiments/) writes the table into docs/paper-claims.md between its markers.

    python experiments/jump_law_xi.py [--out experiments]
"""

from __future__ import annotations

from pathlib import Path

import _docs
import numpy as np
import xarray as xr
from _figures import NX_GLASS, NX_LEAD, Z0_GLASS, Z0_LEAD, parser, pyplot

from heapflow import fit_profile, load_scene, steady_profile

BETAS = {"lead": (0.0, 0.05, 0.1, 0.2, 0.3), "glass": (0.0, 0.005, 0.01, 0.02, 0.05)}
SCENES = {"lead": ("lead-beads", Z0_LEAD, NX_LEAD), "glass": ("glass-beads", Z0_GLASS, NX_GLASS)}
FITTED = ("xi", "xi_stderr", "theta_c", "dip_extent")
DOC = Path(__file__).resolve().parents[1] / "docs" / "paper-claims.md"
BEGIN = "<!-- jump_law_xi: begin (written by python experiments/jump_law_xi.py) -->"
END = "<!-- jump_law_xi: end -->"


def xi_sweep(material: str) -> xr.Dataset:
    name, z0s, nx = SCENES[material]
    base = load_scene(name)
    delta, u, exclude = base.material.jump_length, base.material.trap_energy, base.source.radius
    betas = BETAS[material]
    values = {k: np.full((len(betas), len(z0s)), np.nan) for k in FITTED}
    xi_plus = np.empty(len(betas))
    for i, beta in enumerate(betas):
        for j, z0 in enumerate(z0s):
            scene = load_scene(
                name,
                {
                    "material.jump_law": "energy",
                    "material.jump_growth": beta,
                    "material.jump_length": delta - beta * u,
                    "source.drop_height": float(z0),
                    "numerics.nx": nx,
                },
            )
            ds = steady_profile(scene)
            xi_plus[i] = float(ds["xi_plus"])
            height = ds["height"] - float(ds["height"].isel(x=-1))
            try:
                fit = fit_profile(height, exclude=exclude)
            except ValueError:  # the dip reaches the wall: nothing beyond it to fit
                continue
            for k in FITTED:
                values[k][i, j] = float(fit[k])
    coords = {
        "jump_growth": (
            "jump_growth",
            np.array(betas),
            {"units": "1", "long_name": "beta in delta(e) = delta_0 + beta e"},
        ),
        "drop_height": ("drop_height", z0s, {"units": "m", "long_name": "drop height Z0"}),
    }
    attrs = {
        "xi": ("m", "fitted relaxation length beyond the dip"),
        "xi_stderr": ("m", "standard error of the fitted xi"),
        "theta_c": ("1", "fitted angle of repose"),
        "dip_extent": ("m", "distance of the rim from the source"),
    }
    out = xr.Dataset(
        {
            k: (("jump_growth", "drop_height"), v, {"units": attrs[k][0], "long_name": attrs[k][1]})
            for k, v in values.items()
        },
        coords=coords,
    )
    out["xi_plus"] = ("jump_growth", xi_plus, {"units": "m", "long_name": "far-field xi_+ = -delta(u) / lambda_+"})
    out.attrs.update(scene=name, held="delta(u) = delta_0 + beta u at the scene's jump_length")
    return out


def slopes(data: xr.Dataset) -> np.ndarray:
    """d xi / d Z0 by least squares over the Z0 that could be fitted, per beta."""
    out = []
    for i in range(data.sizes["jump_growth"]):
        xi = data["xi"].isel(jump_growth=i).values
        ok = np.isfinite(xi)
        out.append(np.polyfit(data["drop_height"].values[ok], xi[ok], 1)[0] if ok.sum() >= 2 else np.nan)
    return np.array(out)


def main() -> None:
    args = parser(__doc__).parse_args()
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    merged = {}
    rows = [
        "| material | beta | fitted xi over Z0 (cm) | d xi / d Z0 | Z0 fitted | rim at (cm) |",
        "| --- | ---: | --- | ---: | ---: | --- |",
    ]
    for ax, material in zip(axes, ("lead", "glass"), strict=True):
        data = xi_sweep(material)
        data["xi_slope"] = ("jump_growth", slopes(data), {"units": "1", "long_name": "least-squares d xi / d Z0"})
        merged[material] = data
        for i, beta in enumerate(data["jump_growth"].values):
            ax.plot(
                data["drop_height"] * 100, data["xi"].isel(jump_growth=i) * 100, "o-", ms=3, label=f"beta = {beta:g}"
            )
        ax.set_xlabel("Z0 (cm)")
        ax.set_ylabel("fitted xi (cm)")
        ax.set_title(f"{material}: delta(e) = delta_0 + beta e, delta(u) held", fontsize=8)
        ax.legend(fontsize=6)
        for i, beta in enumerate(data["jump_growth"].values):
            xi = data["xi"].isel(jump_growth=i).values
            fitted = np.isfinite(xi)
            rim = data["dip_extent"].isel(jump_growth=i).values
            print(
                f"{material} beta {beta:g}: xi {np.nanmin(xi) * 100:.3f} .. {np.nanmax(xi) * 100:.3f} cm over "
                f"{int(fitted.sum())}/{xi.size} Z0, d xi / d Z0 = {float(data['xi_slope'][i]):+.4f}, "
                f"rim at {np.nanmin(rim) * 100:.2f} .. {np.nanmax(rim) * 100:.2f} cm"
            )
            rows.append(
                f"| {material} | {beta:g} | {np.nanmin(xi) * 100:.3f} .. {np.nanmax(xi) * 100:.3f} | "
                f"{float(data['xi_slope'][i]):+.4f} | {int(fitted.sum())}/{xi.size} | "
                f"{np.nanmin(rim) * 100:.2f} .. {np.nanmax(rim) * 100:.2f} |"
            )
    fig.tight_layout()
    fig.savefig(args.out / "jump_law_xi.png", dpi=120)
    plt.close(fig)
    out = xr.Dataset()
    for material, data in merged.items():
        for name, var in data.data_vars.items():
            dims = {"jump_growth": f"jump_growth_{material}", "drop_height": f"z0_{material}"}
            out[f"{name}_{material}"] = var.rename({d: dims[str(d)] for d in var.dims})
    out.to_netcdf(args.out / "jump_law_xi.nc")
    if args.out.resolve() == Path(__file__).resolve().parent:
        _docs.write_between_markers(DOC, BEGIN, END, "\n".join(rows))


if __name__ == "__main__":
    main()

"""The paper's figures from heapflow: Fig. 1 (lead, Z0 = 1 to 14 cm), Fig. 2 (xi against Z0), Fig. 3 (glass).

Profiles are the model's steady co-moving shapes.  In the quasi-static limit of
the built-in scenes they equal the closed-form profile to 0.2 % of the relief
(docs/model.md), so the sweeps use `heapflow.steady_profile`; the lead Z0 = 5 cm
panel also shows the transient run's steady shape (`heapflow.run`) on top.
Each profile is fitted with the paper's form beyond its dip (`heapflow.fit_profile`).
As in the paper, the profiles' tails are superimposed (shifted to coincide at the
wall) before h(0), the surface next to the source, is read off.

Writes fig1_lead.png/.nc, fig2_xi.png/.nc and fig3_glass.png/.nc next to this script (or into --out).

    python experiments/paper_figures.py [--out experiments] [--no-run]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import xarray as xr

from heapflow import fit_profile, load_scene, run, steady_profile

Z0_LEAD = np.arange(1.0, 15.0) / 100  # 1 to 14 cm, the paper's range
Z0_GLASS = np.array([0.5, 1.0, 2.0, 3.0, 4.0, 5.0]) / 100


def sweep(scene_name: str, z0s: np.ndarray, nx: int) -> xr.Dataset:
    """Steady shapes against Z0, tails superimposed at the far wall, with their fits."""
    shapes = []
    for z0 in z0s:
        ds = steady_profile(load_scene(scene_name, {"source.drop_height": float(z0), "numerics.nx": nx}))
        shapes.append(ds["height"] - float(ds["height"].isel(x=-1)))  # tails superimposed at the wall
    height = xr.concat(
        shapes,
        dim=xr.DataArray(
            z0s, dims="drop_height", name="drop_height", attrs={"units": "m", "long_name": "drop height Z0"}
        ),
    )
    height.attrs = {"units": "m", "long_name": "height relative to the surface at the wall"}
    fit = fit_profile(height, exclude=load_scene(scene_name).source.radius)
    h0 = height.isel(x=int(np.argmin(height["distance"].values)))
    out = xr.Dataset(
        {
            "height": height,
            "h0": h0.drop_vars(["x", "distance"]).assign_attrs(
                units="m", long_name="surface next to the source, tails superimposed"
            ),
        }
    )
    for name in ("theta_c", "xi", "theta_c_stderr", "xi_stderr", "dip_depth", "dip_extent"):
        out[name] = fit[name]
    out.attrs["scene"] = scene_name
    return out


def figure_profiles(data: xr.Dataset, title: str, path: Path, extra: xr.DataArray | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from heapflow.fitting import paper_form

    fig, ax = plt.subplots(figsize=(7, 4.5))
    d = data["distance"].values
    side = d >= 0
    order = np.argsort(d[side])
    for k, z0 in enumerate(data["drop_height"].values):
        h = data["height"].isel(drop_height=k).values[side][order]
        ax.plot(d[side][order] * 100, h * 100, lw=1, label=f"Z0 = {z0 * 100:g} cm")
        origin = float(data["dip_extent"].isel(drop_height=k))
        x = np.linspace(origin, d.max(), 100)
        # the fitted form, placed by its least-squares amplitude on this profile
        shape = paper_form(
            x - origin, 0.0, float(data["theta_c"].isel(drop_height=k)), float(data["xi"].isel(drop_height=k))
        )
        target = np.interp(x, d[side][order], h)
        ax.plot(x * 100, (shape + np.mean(target - shape)) * 100, "k:", lw=0.8)
    if extra is not None:
        ax.plot(
            extra["distance"].values * 100, extra.values * 100, ".", ms=2, color="k", label="transient run, Z0 = 5 cm"
        )
    ax.set_xlabel("distance from the source (cm)")
    ax.set_ylabel("height, tails superimposed (cm)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    inset = ax.inset_axes([0.68, 0.62, 0.3, 0.33])
    inset.plot(data["drop_height"] * 100, data["h0"] * 100, "o-", ms=3)
    inset.set_xlabel("Z0 (cm)", fontsize=7)
    inset.set_ylabel("h(0) (cm)", fontsize=7)
    inset.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    parser.add_argument("--no-run", action="store_true", help="skip the transient run on Fig. 1")
    args = parser.parse_args()
    lead = sweep("lead-beads", Z0_LEAD, 400)
    glass = sweep("glass-beads", Z0_GLASS, 800)
    extra = None
    if not args.no_run:
        ds = run(load_scene("lead-beads"))
        shape = ds["steady_shape"]
        extra = (shape - float(shape.isel(x=-1))).where(ds["x"] >= 0.1, drop=True)
    lead.to_netcdf(args.out / "fig1_lead.nc")
    glass.to_netcdf(args.out / "fig3_glass.nc")
    figure_profiles(
        lead,
        "Fig. 1: lead beads, centre pour (model: r = 0.5, Gamma = 0.1, u = 0.108 cm, delta = 0.2 cm)",
        args.out / "fig1_lead.png",
        extra,
    )
    figure_profiles(
        glass,
        "Fig. 3: glass beads, side pour (model: r = 0.7, Gamma = 0.01, u = 0.026 cm, delta = 0.025 cm)",
        args.out / "fig3_glass.png",
    )
    xi = xr.Dataset(
        {"xi_lead": lead["xi"].rename(drop_height="z0_lead"), "xi_glass": glass["xi"].rename(drop_height="z0_glass")}
    )
    xi.to_netcdf(args.out / "fig2_xi.nc")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.errorbar(lead["drop_height"] * 100, lead["xi"] * 100, yerr=lead["xi_stderr"] * 100, fmt="o-", ms=3, label="lead")
    ax.errorbar(
        glass["drop_height"] * 100, glass["xi"] * 100, yerr=glass["xi_stderr"] * 100, fmt="s-", ms=3, label="glass"
    )
    ax.set_xlabel("Z0 (cm)")
    ax.set_ylabel("fitted xi (cm)")
    ax.set_title("Fig. 2: xi against Z0 (the model's xi_+ does not depend on Z0)", fontsize=8)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "fig2_xi.png", dpi=120)
    plt.close(fig)
    for name, data in (("lead", lead), ("glass", glass)):
        slope = np.polyfit(data["drop_height"], data["h0"], 1)
        fit_h0 = np.polyval(slope, data["drop_height"])
        print(
            f"{name}: theta_c {float(data['theta_c'].min()):.4f} .. {float(data['theta_c'].max()):.4f}; "
            f"xi {float(data['xi'].min()) * 100:.3f} .. {float(data['xi'].max()) * 100:.3f} cm; "
            f"h(0) = {slope[0]:.4f} Z0 + {slope[1] * 100:.3f} cm, max misfit {np.abs(data['h0'] - fit_h0).max():.2e} m"
        )


if __name__ == "__main__":
    main()

"""Fig. 2 of the paper from heapflow: the fitted xi against Z0 for lead and glass.

The same sweeps as Figs. 1 and 3 (closed form), xi fitted beyond the dip; the model's xi_+
does not depend on Z0.  Writes fig2_xi.png and fig2_xi.nc into --out.

    python experiments/fig2_xi_vs_z0.py [--out experiments]
"""

from __future__ import annotations

import numpy as np
import xarray as xr
from _figures import DPI, NX_GLASS, NX_LEAD, Z0_GLASS, Z0_LEAD, parser, pyplot, sweep


def main() -> None:
    args = parser(__doc__).parse_args()
    lead = sweep("lead-beads", Z0_LEAD, NX_LEAD)
    glass = sweep("glass-beads", Z0_GLASS, NX_GLASS)
    xi = xr.Dataset(
        {
            "xi_lead": lead["xi"].rename(drop_height="z0_lead"),
            "xi_stderr_lead": lead["xi_stderr"].rename(drop_height="z0_lead"),
            "xi_glass": glass["xi"].rename(drop_height="z0_glass"),
            "xi_stderr_glass": glass["xi_stderr"].rename(drop_height="z0_glass"),
        }
    )
    xi.attrs["command"] = lead.attrs["command"]
    xi.to_netcdf(args.out / "fig2_xi.nc")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.6), layout="constrained")
    for data, fmt, label in ((lead, "o-", "lead"), (glass, "s-", "glass")):
        ax.errorbar(
            data["drop_height"] * 100,
            data["xi"] * 100,
            yerr=data["xi_stderr"] * 100,
            fmt=fmt,
            ms=4,
            capsize=2,
            label=f"{label} beads",
        )
    ax.set_xlabel("drop height Z₀ (cm)")
    ax.set_ylabel("fitted relaxation length ξ (cm)")
    ax.set_title("Fig. 2: the fitted ξ against the drop height\n(the model's ξ₊ does not depend on Z₀)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.savefig(args.out / "fig2_xi.png", dpi=DPI)
    plt.close(fig)
    for name, data in (("lead", lead), ("glass", glass)):
        slope = np.polyfit(data["drop_height"], data["xi"], 1)[0]
        print(
            f"{name}: xi {float(data['xi'].min()) * 100:.3f} .. {float(data['xi'].max()) * 100:.3f} cm, "
            f"d xi / d Z0 = {slope:.4f}"
        )


if __name__ == "__main__":
    main()

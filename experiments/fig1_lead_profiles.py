"""Fig. 1 of the paper from heapflow: lead profiles for Z0 = 1 to 14 cm with their fits; inset h(0) against Z0.

Steady profiles of the lead scene (closed form, nx = 400), tails superimposed at the wall, each
fitted with the paper's form beyond its dip; the transient run at the scene's Z0 = 5 cm on top.
Writes fig1_lead.png and fig1_lead.nc (the profiles, h(0), the fits) into --out.

    python experiments/fig1_lead_profiles.py [--out experiments] [--no-run]
"""

from __future__ import annotations

from _figures import NX_LEAD, Z0_LEAD, figure_profiles, parser, report, sweep, title

from heapflow import load_scene, run

LEAD_WORDS = "Fig. 1: steady profiles of the lead heap for drop heights Z₀ = 1 to 14 cm"


def main() -> None:
    cli = parser(__doc__)
    cli.add_argument("--no-run", action="store_true", help="skip the transient run")
    args = cli.parse_args()
    lead = sweep("lead-beads", Z0_LEAD, NX_LEAD)
    extra = None
    if not args.no_run:
        ds = run(load_scene("lead-beads"))
        shape = ds["steady_shape"]
        extra = (shape - float(shape.isel(x=-1))).where(ds["x"] >= 0.1, drop=True)
        lead["run_steady_shape"] = (
            extra.drop_vars("distance")
            .rename(x="x_run")
            .assign_attrs(units="m", long_name="transient run's steady shape at Z0 = 5 cm, tail at the wall")
        )
    lead.to_netcdf(args.out / "fig1_lead.nc")
    figure_profiles(lead, title("lead-beads", LEAD_WORDS), args.out / "fig1_lead.png", extra)
    print(report("lead", lead))


if __name__ == "__main__":
    main()

"""Fig. 3 of the paper from heapflow: glass profiles, side pour, lowest flux, with their fits; inset h(0).

Steady profiles of the glass scene (closed form, nx = 800) for Z0 = 0.5 to 5 cm, tails superimposed
at the far wall, fitted with the paper's form beyond the dip and beyond the 0.5 cm funnel radius.
Writes fig3_glass.png and fig3_glass.nc into --out.

    python experiments/fig3_glass_profiles.py [--out experiments]
"""

from __future__ import annotations

from _figures import NX_GLASS, Z0_GLASS, figure_profiles, parser, report, sweep, title

GLASS_WORDS = "Fig. 3: steady profiles of the glass heap for drop heights Z₀ = 0.5 to 5 cm, lowest flux"


def main() -> None:
    args = parser(__doc__).parse_args()
    glass = sweep("glass-beads", Z0_GLASS, NX_GLASS)
    glass.to_netcdf(args.out / "fig3_glass.nc")
    figure_profiles(glass, title("glass-beads", GLASS_WORDS), args.out / "fig3_glass.png")
    print(report("glass", glass))


if __name__ == "__main__":
    main()

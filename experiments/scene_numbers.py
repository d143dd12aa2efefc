"""What a scene's parameters give in the paper's steady model.

Prints theta_c, the eigenvalues, xi_+ and xi_-, and the shape of the analytic
profile: where the rim (the highest point) stands and how high above the
source, and the height at the wall.  These are the numbers quoted in the
comments of the built-in scene files.

    python experiments/scene_numbers.py [SCENE ...] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse

import numpy as np

from heapflow import SteadyModel, builtin_scenes, load_scene
from heapflow.scene import parse_override


def describe(scene) -> str:
    model = SteadyModel.from_scene(scene)
    reach = scene.cell.width / 2 if scene.source.position == "center" else scene.cell.width
    distance = np.linspace(0.0, reach, 200_001)
    fields = model.solve(distance)
    h = fields["height"]
    i = int(np.argmax(h))
    lp, lm = model.eigenvalues
    lines = [
        f"{scene.name}: {scene.title}",
        f"  theta_c = (1-r)u/(r delta) = {model.theta_c:.4f};  regime {model.regime}",
        f"  lambda_+ = {lp:.5g}, lambda_- = {lm:.5g}",
        f"  xi_+ = {model.xi_plus * 100:.4g} cm, xi_- = {model.xi_minus * 100:.4g} cm"
        + (f", wavelength {model.wavelength * 100:.4g} cm" if model.wavelength else ""),
        f"  slope at the source {fields['slope'][0]:.3g}; lowest slope {fields['slope'].min():.3g} "
        f"at {distance[np.argmin(fields['slope'])] * 100:.3g} cm",
        f"  rim: {h[i] * 100:.3f} cm above the source at {distance[i] * 100:.3f} cm from it",
        f"  at the wall ({reach * 100:.3g} cm): height {h[-1] * 100:.3f} cm, slope {fields['slope'][-1]:.4f}, "
        f"energy {fields['energy'][-1] * 100:.4f} cm",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=list(builtin_scenes()))
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    overrides = dict(parse_override(t) for t in args.overrides)
    for name in args.scenes:
        print(describe(load_scene(name, overrides)))


if __name__ == "__main__":
    main()

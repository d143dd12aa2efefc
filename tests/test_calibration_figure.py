"""The figure of a calibration (``heapflow plot cal.nc``, ``calibration_figure``): each profile's points and
fitted model against the distance from the source, the residuals below, checked against what the test
knows without the figure: the profiles it wrote (folded about the source and ordered by distance here),
the file's ragged array sliced here by its counts, and the colour map at each profile's drop height.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from PIL import Image

from heapflow.analysis.plotting import CMAP, DPI, calibration_figure, figure_of
from heapflow.cli import main
from heapflow.model.steady import SteadyModel

TRUTH = {"restitution": 0.5, "trap_energy": 1.08e-3, "jump_length": 2.0e-3, "gamma": 0.1}  # lead-beads
Z0 = (0.02, 0.05, 0.09)
#: points of each profile on 0-0.1 m, different counts so that a profile given another's slice of the
#: ragged array shows
POINTS = (31, 25, 37)
#: across both sides of the source, which sits at no point and between no symmetric pair: every distance
#: is distinct, so the order by distance is the same however ties would be broken
SOURCE_AT = 0.0337
FREE = "material.restitution,material.gamma,material.trap_energy"


def _write_csvs(folder: Path, weighted: bool) -> list[tuple[Path, np.ndarray, np.ndarray, float]]:
    rng = np.random.default_rng(5)
    out = []
    for z0, n in zip(Z0, POINTS, strict=True):
        x = np.linspace(0.0, 0.1, n)
        d = np.abs(x - SOURCE_AT)
        h = SteadyModel(**TRUTH, drop_height=z0).solve(d)["height"] + 0.12  # heights from the floor
        sigma = 0.01 * np.ptp(h)
        h = h + sigma * rng.standard_normal(n)
        path = folder / f"{'w' if weighted else 'u'}{round(z0 * 100):02d}.csv"
        header = "x [m],h [m],sigma [m]" if weighted else "x [m],h [m]"
        rows = [
            f"{a!r},{b!r}" + (f",{float(sigma)!r}" if weighted else "")
            for a, b in zip(x.tolist(), h.tolist(), strict=True)
        ]
        path.write_text(f"# source.drop_height = {z0}\n{header}\n" + "\n".join(rows) + "\n")
        out.append((path, d, h, sigma))
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    folder = tmp_path_factory.mktemp("calfig")
    made: dict[str, object] = {}
    for kind, weighted in (("weighted", True), ("unweighted", False)):
        written = _write_csvs(folder, weighted)
        cal = folder / f"cal-{kind}.nc"
        args = ["calibrate", *map(str, [w[0] for w in written]), "--scene", "lead-beads", "--free", FREE]
        assert main([*args, "--source-at", str(SOURCE_AT), "-o", str(cal)]) == 0
        with xr.open_dataset(cal) as ds:
            made[kind] = (ds.load(), written, cal)
    return made


def _lines(fig) -> dict[str, object]:
    return {line.get_gid(): line for ax in fig.axes for line in ax.get_lines() if line.get_gid()}


@pytest.mark.parametrize("kind", ["weighted", "unweighted"])
def test_the_figure_draws_every_profile_and_its_residuals(files, kind: str) -> None:
    ds, written, _ = files[kind]
    fig = calibration_figure(ds)
    lines = _lines(fig)
    assert sorted(lines) == sorted(f"{what} {k}" for what in ("data", "model", "residual") for k in range(len(Z0)))
    ends = np.cumsum(ds["profile_points"].values)
    for k, (_, d, h, sigma) in enumerate(written):
        order = np.argsort(d)  # distinct distances (POINTS and SOURCE_AT above)
        where = slice(int(ends[k] - ds["profile_points"].values[k]), int(ends[k]))
        assert np.array_equal(np.sort(ds["distance"].values[where]), d[order])  # the file keeps our points
        # the figure's points are the profile we wrote, in cm, ordered by distance: the CSV holds repr()
        # (exact), and the factor 100 rounds by at most 1 ulp (1.1e-16 relative)
        data = lines[f"data {k}"]
        np.testing.assert_allclose(data.get_xdata(), d[order] * 100, rtol=3e-16, atol=0)
        np.testing.assert_allclose(data.get_ydata(), h[order] * 100, rtol=3e-16, atol=0)
        model = ds["model_height"].values[where][np.argsort(ds["distance"].values[where])]
        np.testing.assert_allclose(lines[f"model {k}"].get_xdata(), d[order] * 100, rtol=3e-16, atol=0)
        np.testing.assert_allclose(lines[f"model {k}"].get_ydata(), model * 100, rtol=3e-16, atol=0)
        # residual: the heights we wrote minus the file's model, over the sigma we wrote (weighted) or in mm.
        # h and the model are ~0.12 m, so h - model carries ~1e-17 m of rounding on residuals of ~1e-4 m
        # (1e-13 relative; the file's residual was formed the same way); bound 1e-11
        expected = (h[order] - model) / sigma if kind == "weighted" else (h[order] - model) * 1000
        np.testing.assert_allclose(lines[f"residual {k}"].get_ydata(), expected, rtol=1e-11, atol=0)
        # colour: the colour map at the drop height's place between the smallest and the largest (to one of
        # the map's 256 entries, which is how matplotlib quantises it)
        place = (Z0[k] - min(Z0)) / (max(Z0) - min(Z0))
        np.testing.assert_allclose(data.get_color(), CMAP(place), atol=1 / CMAP.N)
    # the title's estimates: each number read back equals the file's to the digits printed
    title = " ".join(fig.get_suptitle().split())
    for symbol, name, scale, unit in (
        ("r", "restitution", 1, ""),
        ("Γ", "gamma", 1, ""),
        ("u", "trap_energy", 1e-3, " mm"),
    ):
        found = re.search(rf"\b{symbol} = ([0-9.]+) ± ([0-9.]+){unit}", title)
        assert found, (symbol, title)
        digits = len(found.group(1).partition(".")[2])
        assert abs(float(found.group(1)) * scale - float(ds[name])) <= 0.51 * 10.0**-digits * scale
        assert abs(float(found.group(2)) * scale - float(ds[f"{name}_stderr"])) <= 0.51 * 10.0**-digits * scale
    if kind == "weighted":
        assert f"χ²/dof = {float(ds['chi2']) / int(ds['dof']):.3g} ({int(ds['dof'])} dof)" in title
        assert fig.axes[1].get_ylabel() == "residual / σ"
    else:
        assert f"√(χ²/dof) = {np.sqrt(float(ds['chi2']) / int(ds['dof'])) * 1000:.3g} mm" in title
        assert fig.axes[1].get_ylabel() == "residual (mm)"
    assert int(ds["dof"]) == sum(POINTS) - len(Z0) - 3  # points minus offsets minus free keys
    assert fig.axes[1].get_xlabel() == "distance from the source (cm)"
    assert fig.axes[-1].get_ylabel() == "drop height Z₀ (cm)"  # the colour bar


def test_figure_of_dispatches_on_the_calibration_product(files) -> None:
    ds, _, _ = files["weighted"]
    assert "data 0" in _lines(figure_of(ds))
    no_product = ds.copy()
    no_product.attrs = {k: v for k, v in ds.attrs.items() if k != "product"}
    with pytest.raises(KeyError):  # without the product it is taken for a run file, which has x
        figure_of(no_product)


def test_heapflow_plot_writes_the_calibration_png(files, tmp_path: Path, capsys) -> None:
    ds, _, cal = files["weighted"]
    out = tmp_path / "cal.png"
    assert main(["plot", str(cal), "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    fig = calibration_figure(ds)
    with Image.open(out) as png:
        assert png.size == (round(fig.get_figwidth() * DPI), round(fig.get_figheight() * DPI))
        grey = np.asarray(png.convert("L"), dtype=float)
        rgb = np.asarray(png.convert("RGB")).astype(np.int32)
    # not blank: measured 6.7 % of the pixels darker than 250 and 1545 distinct colours (the colour map's
    # points, anti-aliasing); a figure of the same size with its two empty axes and a four-line title has
    # 1.3 % and 256 (the grey levels of anti-aliased black): bounds about a factor 2 from either
    assert np.mean(grey < 250) > 0.03
    assert np.unique((rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]).size > 600

"""plot, fit and show on every kind of file heapflow writes: a steady file, a run file of the pde engine
and of the automaton, and a sweep file (issue 15, the scientist's workflow).  The four files are written
once per module, small (nx = 40, 20000 grains, a 2-member sweep on nx = 20)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from matplotlib.image import imread

from heapflow import fit_profile, load_scene, open_output, run, steady_profile, sweep, write_netcdf

KINDS = ("steady", "run", "automaton", "sweep")
Z0S = [0.02, 0.05]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("workflow")
    paths = {kind: folder / f"{kind}.nc" for kind in KINDS}
    write_netcdf(steady_profile(load_scene("lead-beads", {"numerics.nx": 40})), paths["steady"])
    run(load_scene("lead-beads", {"numerics.nx": 40}), paths["run"])
    run(load_scene("lead-beads", {"engine": "automaton", "automaton.grains": 20000}), paths["automaton"])
    sweep(
        load_scene("lead-beads", {"numerics.nx": 20}),
        {"source.drop_height": Z0S},
        paths["sweep"],
        workers=1,
        progress=False,
    )
    return paths


@pytest.mark.parametrize("kind", KINDS)
def test_plot_writes_a_png_of_the_figure(cli, files: dict[str, Path], tmp_path: Path, kind: str) -> None:
    from heapflow.analysis.plotting import DPI, figure_of

    out = tmp_path / f"{kind}.png"
    result = cli("plot", str(files[kind]), "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stdout.strip() == f"wrote {out}"
    image = imread(out)
    with open_output(files[kind]) as ds:
        fig = figure_of(ds.load())
    width, height = fig.get_size_inches() * DPI
    assert image.shape[:2] == (round(height), round(width))  # a PNG of the figure, at its size
    assert image.shape[2] in (3, 4) and float(image[..., :3].std()) > 0.05  # not a blank canvas
    colorbars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    if kind in ("run", "automaton", "sweep"):  # a family of curves: profiles over time, members
        assert len(colorbars) == 1
    if kind == "sweep":
        assert colorbars[0].get_ylabel() == "Z₀ (cm)"
        curves = fig.axes[0].get_lines()
        assert len(curves) == 2 * len(Z0S)  # each member's steady shape and its analytic profile
        assert curves[0].get_color() != curves[2].get_color()
    else:  # the steady shape (or profile) with the fit and its uncertainties in the legend
        legend = fig.axes[-1 - len(colorbars) if kind != "steady" else -1].get_legend()
        texts = [t.get_text() for t in legend.get_texts()]
        assert any("±" in text and r"\theta_c" in text for text in texts), texts
        if kind != "steady":
            assert any(text.startswith("analytic profile") for text in texts), texts
    for text in fig.findobj(lambda artist: hasattr(artist, "get_fontsize") and hasattr(artist, "get_text")):
        if text.get_text():
            assert text.get_fontsize() >= 9.5, text.get_text()


@pytest.mark.parametrize("kind", ["steady", "run", "automaton"])
def test_fit_of_one_profile_matches_fit_profile(cli, files: dict[str, Path], tmp_path: Path, kind: str) -> None:
    out = tmp_path / "fit.nc"
    result = cli("fit", str(files[kind]), "-o", str(out))
    assert result.returncode == 0, result.stderr
    with open_output(files[kind]) as ds:
        profile = ds["steady_shape"] if "steady_shape" in ds else ds["height"]
        expected = fit_profile(profile.load())
    with xr.open_dataset(out) as written:
        assert float(written["theta_c"]) == pytest.approx(float(expected["theta_c"]))
        assert float(written["xi"]) == pytest.approx(float(expected["xi"]))
        assert written.attrs["product"] == "fit"
    assert f"theta_c    {float(expected['theta_c']):.6g}" in result.stdout


def test_fit_of_a_sweep_fits_every_member(cli, files: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "fit.nc"
    result = cli("fit", str(files["sweep"]), "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    with open_output(files["sweep"]) as ds, xr.open_dataset(out) as fit:
        assert fit["theta_c"].dims == ("source_drop_height",)
        assert fit["source_drop_height"].values.tolist() == Z0S
        for k, z0 in enumerate(Z0S):
            single = fit_profile(ds["steady_shape"].isel(source_drop_height=k).load())
            for name in ("theta_c", "theta_c_stderr", "xi", "xi_stderr"):
                assert float(fit[name].isel(source_drop_height=k)) == pytest.approx(float(single[name])), name
            row = next(line for line in result.stdout.splitlines() if line.split()[:1] == [f"{z0:g}"])
            assert f"{float(single['theta_c']):.6g}" in row and f"{float(single['xi']):.6g}" in row
        assert fit["theta_c"].attrs["units"] == "1" and fit["xi"].attrs["units"] == "m"
    assert "source.drop_height [m]" in result.stdout
    shown = cli("show", str(out))  # the fit is a heapflow file too
    assert shown.returncode == 0 and "[?]" not in shown.stdout, shown.stderr
    cli("plot", str(out), "-o", str(tmp_path / "fit.png")).assert_refused("plot the file it fitted")


def test_fit_of_a_sweep_without_o_prints_the_table(cli, files: dict[str, Path]) -> None:
    result = cli("fit", str(files["sweep"]))
    assert result.returncode == 0, result.stderr
    assert len([line for line in result.stdout.splitlines() if line.strip()[:4] in ("0.02", "0.05")]) == 2


def test_show_of_a_sweep_says_what_varies(cli, files: dict[str, Path]) -> None:
    result = cli("show", str(files["sweep"]))
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "[?]" not in out
    assert "Z0 = (varied)" in out
    assert "Z0 = 0.05 m" not in out  # the base scene's value is not any member's
    line = next(line for line in out.splitlines() if line.strip().startswith("source.drop_height"))
    assert "0.02, 0.05" in line and "[m]" in line
    assert "status(source_drop_height) [flag: 0 pending, 1 done, 2 failed]" in out
    assert "message(source_drop_height) [text]" in out


@pytest.mark.parametrize("kind", ["steady", "run", "automaton"])
def test_show_of_other_files_prints_units(cli, files: dict[str, Path], kind: str) -> None:
    result = cli("show", str(files[kind]))
    assert result.returncode == 0, result.stderr
    assert "[?]" not in result.stdout and "(varied)" not in result.stdout
    assert "Z0 = 0.05 m" in result.stdout


def test_plot_refuses_a_file_it_cannot_draw(cli, files: dict[str, Path], tmp_path: Path) -> None:
    with open_output(files["sweep"]) as ds:
        bare = ds.drop_vars("steady_shape").load()
    bare.attrs["steady_shape"] = "left out: the members do not share one grid"
    path = tmp_path / "bare.nc"
    write_netcdf(bare, path)
    cli("plot", str(path), "-o", str(tmp_path / "bare.png")).assert_refused("no steady_shape to plot")
    cli("fit", str(path)).assert_refused("no steady_shape to fit")


def test_fit_members_leaves_members_not_done_out(files: dict[str, Path]) -> None:
    from heapflow.analysis.members import fit_members

    with open_output(files["sweep"]) as ds:
        ds = ds.load()
    ds["status"][0] = 2  # failed
    ds["steady_shape"][0] = np.nan
    fit = fit_members(ds)
    assert np.isnan(float(fit["theta_c"][0])) and np.isfinite(float(fit["theta_c"][1]))
    assert fit.attrs["members_not_fitted"] == "1"


@pytest.mark.slow  # a cluster of its own (3 s of the default run's budget): `tox -e slow`
def test_sweep_prints_no_dashboard_warning_when_port_8787_is_taken(cli, tmp_path: Path) -> None:
    """The scheduler's HTTP routes go to a free port: no "Port 8787 is already in use" on stderr."""
    import socket

    with socket.socket() as taken:
        try:
            taken.bind(("", 8787))
            taken.listen()
        except OSError:
            pass  # taken already: the same situation
        result = cli(
            "sweep", "lead-beads", "--set", "numerics.nx=20", "--vary", "source.drop_height=0.05",
            "--workers", "1", "-q", "-o", str(tmp_path / "one.nc"),
        )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "8787" not in result.stderr and "dashboard" not in result.stderr.lower(), result.stderr

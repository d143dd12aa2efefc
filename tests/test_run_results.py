"""What a run ends with (issue 15): the progress bar toward the steady state, the results printed by
`heapflow run`, `steady` and `sweep`, the analytic constants in run files, a light start-up, and
Ctrl-C anywhere giving one line and 130 (but not once the output is complete)."""

from __future__ import annotations

import contextlib
import importlib
import io
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import xarray as xr

import heapflow
from heapflow import cli as cli_module
from heapflow import driver, load_scene
from heapflow.engines.pde.trackers import SteadyTranslationTracker
from heapflow.model import SteadyModel

FAST = ("--set", "numerics.nx=30")


@pytest.fixture(scope="module")
def lead_file(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """`heapflow run lead-beads` at nx = 30: the file and what the command printed."""
    path = tmp_path_factory.mktemp("results") / "li.nc"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = cli_module.main(["run", "lead-beads", *FAST, "-o", str(path)])
    assert code == 0
    yield path, buffer.getvalue()


# -- item 4: the progress bar ------------------------------------------------------------------------


class _Bars:
    """The driver's progress bars, drawn to a buffer as on a terminal."""

    def __init__(self) -> None:
        self.bars: list[Any] = []
        self.text = io.StringIO()

    def __call__(self, engine: Any) -> Any:
        from tqdm import tqdm

        p = engine.progress
        bar = tqdm(total=p.total, unit=p.unit, desc=p.desc, file=self.text, disable=False, mininterval=0)
        self.bars.append(bar)
        return bar


def test_the_bar_ends_at_100_percent_on_a_steady_run(monkeypatch: pytest.MonkeyPatch) -> None:
    bars = _Bars()
    monkeypatch.setattr(driver, "_progress_bar", bars)
    scene = load_scene("lead-beads", {"numerics.nx": 30})
    ds = driver.run(scene, progress=True)
    assert ds.attrs["steady_state_reached"] == "yes"
    (bar,) = bars.bars
    assert bar.total == 100.0 and bar.n == bar.total
    assert float(ds["t"][-1]) < 0.2 * scene.numerics.t_end  # by time alone the bar would stand far below
    assert "100%" in bars.text.getvalue()
    # and it moved along the way, not in one jump at the end
    shown = [int(m) for m in re.findall(r"heapflow run: +(\d+)%", bars.text.getvalue())]
    assert len(set(shown)) > 3 and shown == sorted(shown)


def test_the_bar_reaches_its_ceiling_at_t_end(monkeypatch: pytest.MonkeyPatch) -> None:
    bars = _Bars()
    monkeypatch.setattr(driver, "_progress_bar", bars)
    ds = driver.run(load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 100.0}), progress=True)
    assert ds.attrs["steady_state_reached"] == "no"
    assert bars.bars[0].n == 100.0


def test_the_automaton_bar_counts_grains(monkeypatch: pytest.MonkeyPatch) -> None:
    bars = _Bars()
    monkeypatch.setattr(driver, "_progress_bar", bars)
    grains = {"engine": "automaton", "automaton.grains": 2000, "automaton.snapshot_every": 500}
    driver.run(load_scene("lead-beads", grains), progress=True)
    (bar,) = bars.bars
    assert bar.unit == "grain" and bar.total == 2000 and bar.n == 2000


def test_fraction_is_a_log_scale_of_the_spread_then_the_confirmations() -> None:
    class Model:
        source_flux = 1.0

        class domain:
            length = 1.0

    tracker = SteadyTranslationTracker(Model(), interrupts=1.0, tol=1e-4, confirm=3)  # type: ignore[arg-type]
    assert tracker.fraction() == 0.0
    x = np.linspace(0, 1, 5)
    tracker.observe(0.0, np.zeros(5))
    tracker.observe(1.0, 1.0 * x)  # spread 0.5 of W/width: the largest, the start of the scale
    assert tracker.fraction() == 0.0
    tracker.observe(2.0, 1.0 * x + 0.5 * x * np.sqrt(1e-4 / 0.5) / 0.5 + 1.0)
    middle = tracker.fraction()
    assert 0.3 < middle < 0.6  # half way down in log scale: 0.9 * 1/2
    assert tracker.fraction() == pytest.approx(0.45, abs=0.01)
    h = tracker._prev[1]  # type: ignore[index]
    for k in range(3):
        h = h + 1.0
        tracker.observe(3.0 + k, h)  # uniform rate: steady checks in a row
    assert tracker.reached and tracker.fraction() == 1.0


# -- item 5: the results -----------------------------------------------------------------------------


def test_run_prints_its_results(lead_file: tuple[Path, str]) -> None:
    path, out = lead_file
    scene = load_scene("lead-beads", {"numerics.nx": 30})
    with xr.open_dataset(path) as ds:
        steady_time = float(ds["steady_time"])
        deviation = float(ds["deviation_from_analytic"])
    lines = out.strip().splitlines()
    assert lines[0].startswith(f"wrote {path}: ")
    assert f"steady since t = {steady_time:g} s" in out
    speed = re.search(r"speed +c = (\S+) m/s; W/width = (\S+) m/s", out)
    assert speed, out
    scale = scene.source.flux / scene.cell.width
    assert float(speed.group(2)) == pytest.approx(scale, rel=1e-6)
    assert float(speed.group(1)) == pytest.approx(scale, rel=5e-6)  # a closed cell: c = W/width to the digits shown
    model = SteadyModel.from_scene(scene)
    theta = re.search(r"theta_c +(\S+) \+- (\S+) \(fit of the steady shape\); analytic (\S+)", out)
    assert theta, out
    assert float(theta.group(3)) == pytest.approx(model.theta_c, rel=1e-5)
    fit = heapflow.fit_profile(xr.load_dataset(path)["steady_shape"], exclude=scene.source.radius)
    assert float(theta.group(1)) == pytest.approx(float(fit["theta_c"]), rel=1e-5)
    xi = re.search(r"xi +(\S+) \+- \S+ m \(fit of the steady shape\); analytic (\S+) m", out)
    assert xi and float(xi.group(2)) == pytest.approx(model.xi_plus, rel=1e-5), out
    assert f"deviation  {deviation:.3g} of the relief" in out
    assert re.search(r"wall time +\d+\.\d s", out)


def test_run_file_holds_the_analytic_constants(lead_file: tuple[Path, str]) -> None:
    path, _ = lead_file
    model = SteadyModel.from_scene(load_scene("lead-beads", {"numerics.nx": 30}))
    with xr.open_dataset(path) as ds:
        assert float(ds["analytic_theta_c"]) == model.theta_c
        assert float(ds["analytic_xi_plus"]) == model.xi_plus
        for name in ("analytic_theta_c", "analytic_xi_plus"):
            assert {"units", "long_name", "comment"} <= set(ds[name].attrs)


def test_automaton_file_holds_the_same_analytic_constants() -> None:
    overrides = {"engine": "automaton", "automaton.grains": 2000, "automaton.snapshot_every": 500}
    scene = load_scene("lead-beads", overrides)
    ds = heapflow.run(scene)
    model = SteadyModel.from_scene(scene)
    assert float(ds["analytic_theta_c"]) == model.theta_c
    assert float(ds["analytic_xi_plus"]) == model.xi_plus


def test_a_run_short_of_steady_says_so(cli, tmp_path: Path) -> None:
    out = tmp_path / "short.nc"
    result = cli("run", "lead-beads", "--set", "numerics.nx=20", "--set", "numerics.t_end=100", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "NOT steady: Reached final time" in result.stdout
    model = SteadyModel.from_scene(load_scene("lead-beads"))
    assert f"analytic {model.theta_c:.6g} (no fit of the steady shape)" in result.stdout


def test_steady_prints_theta_c_regime_and_decay_lengths(cli, tmp_path: Path) -> None:
    out = tmp_path / "s.nc"
    result = cli("steady", "lead-beads", "-o", str(out))
    assert result.returncode == 0, result.stderr
    model = SteadyModel.from_scene(load_scene("lead-beads"))
    assert f"theta_c    {model.theta_c:.6g}" in result.stdout
    assert f"regime     {model.regime} eigenvalues" in result.stdout
    assert f"xi_+ = {model.xi_plus:.6g} m, xi_- = {model.xi_minus:.6g} m" in result.stdout
    assert result.stdout.startswith(f"wrote {out}")


def test_sweep_summary_is_a_table_of_the_members() -> None:
    ds = xr.Dataset(
        {
            "status": (
                ("source_drop_height",),
                np.array([1, 2], dtype=np.int8),
                {"flag_meanings": "pending done failed"},
            ),
            "translation_speed": (("source_drop_height",), [5e-5, np.nan]),
            "steady_time": (("source_drop_height",), [1260.0, np.nan]),
            "deviation_from_analytic": (("source_drop_height",), [0.0424, np.nan]),
        },
        coords={"source_drop_height": [0.02, 0.05]},
        attrs={"members_total": "2", "members_done": "1"},
    )
    text = cli_module._sweep_summary(ds, Path("sw.nc"))
    lines = text.splitlines()
    assert lines[0] == "wrote sw.nc: 2 members, 1 done"
    assert lines[1].split() == ["source_drop_height", "status", "speed", "m/s", "steady_time", "s", "deviation"]
    assert lines[2].split() == ["0.02", "done", "5e-05", "1260", "0.0424"]
    assert lines[3].split() == ["0.05", "failed", "-", "-", "-"]


# -- item 9: start-up --------------------------------------------------------------------------------

HEAVY = ("numba", "pde", "xarray", "scipy", "netCDF4", "numpy", "distributed", "matplotlib")


@pytest.mark.parametrize("code", ["import heapflow", "import heapflow.cli", "import heapflow.scene"])
def test_light_imports(code: str) -> None:
    probe = f"{code}; import sys; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    assert proc.stdout.strip() == ""


@pytest.mark.parametrize("argv", [["--help"], ["scenes"], ["run", "--help"]])
def test_help_and_scenes_import_no_heavy_library(argv: list[str]) -> None:
    probe = (
        "import sys\nfrom heapflow.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
        f"print('LOADED', ' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].strip() == "LOADED"


def test_the_public_names_still_resolve() -> None:
    from heapflow import OutputFileError, SceneError, run, steady_profile

    assert run is driver.run and issubclass(SceneError, Exception) and issubclass(OutputFileError, Exception)
    assert callable(steady_profile)
    assert set(heapflow.__all__) <= set(dir(heapflow))
    for name in heapflow.__all__:
        assert getattr(heapflow, name) is not None
    importlib.import_module("heapflow.sweep")  # binds the subpackage to heapflow.sweep: stays the function

    assert callable(heapflow.sweep) and heapflow.sweep is sys.modules["heapflow.sweep"].sweep
    from heapflow import sweep

    assert sweep is heapflow.sweep
    with pytest.raises(AttributeError):
        _ = heapflow.no_such_name  # type: ignore[attr-defined]


def test_errors_of_unimported_layers_are_still_one_line(cli) -> None:
    cli("run", "lead-beads", "--set", "material.restitution=1.5").assert_refused("material.restitution")


# -- item 13: Ctrl-C ---------------------------------------------------------------------------------


def _interrupt(*args: Any, **kwargs: Any) -> Any:
    raise KeyboardInterrupt


def test_ctrl_c_while_importing_is_one_line_and_130(cli, monkeypatch: pytest.MonkeyPatch) -> None:
    import heapflow.scene

    monkeypatch.setattr(heapflow.scene, "load_scene", _interrupt)  # what _load calls first (the imports)
    result = cli("steady", "lead-beads")
    assert result.returncode == 130
    assert result.stderr.strip() == "heapflow: interrupted"


def test_ctrl_c_while_parsing_is_one_line_and_130(cli, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli_module, "build_parser", _interrupt)
    result = cli("scenes")
    assert result.returncode == 130 and result.stderr.strip() == "heapflow: interrupted"


def test_python_dash_m_ctrl_c_at_import_is_one_line(tmp_path: Path) -> None:
    """A KeyboardInterrupt raised while heapflow.cli is imported (python -m heapflow)."""
    boot = tmp_path / "sitecustomize.py"
    boot.write_text(
        "import builtins\n_real = builtins.__import__\n"
        "def _imp(name, *a, **k):\n"
        "    if name == 'cli' and len(a) >= 4 and a[3] == 1:  # from .cli import main, in heapflow/__main__.py\n"
        "        raise KeyboardInterrupt\n"
        "    return _real(name, *a, **k)\n"
        "builtins.__import__ = _imp\n"
    )
    env = {**__import__("os").environ, "PYTHONPATH": f"{tmp_path}:{Path(heapflow.__file__).parent.parent}"}
    proc = subprocess.run([sys.executable, "-m", "heapflow", "scenes"], capture_output=True, text=True, env=env)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "heapflow: interrupted"


def test_a_late_ctrl_c_after_the_file_is_written_keeps_success(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cli_module, "_run_summary", _interrupt)  # Ctrl-C just after "wrote li.nc"
    out = tmp_path / "li.nc"
    result = cli("run", "lead-beads", "--set", "numerics.nx=20", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"wrote {out}"
    assert out.is_file() and not Path(f"{out}.part").exists()
    assert xr.open_dataset(out).attrs["steady_state_reached"] == "yes"


def test_ctrl_c_while_the_results_are_finished_is_held(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A Ctrl-C (SIGINT) arriving while the driver derives the results and writes the final file:
    held until the file is complete, then dropped; the run is a success."""
    import os
    import signal

    real = driver._derived

    def derived_then_ctrl_c(*args: Any) -> Any:
        os.kill(os.getpid(), signal.SIGINT)
        return real(*args)

    monkeypatch.setattr(driver, "_derived", derived_then_ctrl_c)
    out = tmp_path / "held.nc"
    ds = driver.run(load_scene("lead-beads", {"numerics.nx": 20}), out)
    assert ds.attrs["steady_state_reached"] == "yes" and out.is_file() and not Path(f"{out}.part").exists()


def test_a_late_ctrl_c_after_steady_writes_keeps_success(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli_module, "_steady_summary", _interrupt)
    out = tmp_path / "s.nc"
    result = cli("steady", "lead-beads", "-o", str(out))
    assert result.returncode == 0 and result.stdout.strip() == f"wrote {out}" and out.is_file()

"""Extreme inputs (project issue 17): a resumed state far beyond the scene, a profile with no relief, a
huge text key, a tiny Gamma, every float key at 1e308 / 1e-308 / -1e308, Ctrl-C during a sweep.  Each is
refused in one line naming the key (exit status 2, no traceback, no numpy RuntimeWarning) or explained."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import netCDF4
import numpy as np
import pytest
import xarray as xr

from heapflow import SceneError, fit_profile, load_scene, run
from heapflow.engines import PDEEngine, make_engine
from heapflow.engines.pde.engine import implausible_state
from heapflow.io.netcdf import record_checksum as _checksum
from heapflow.model.validity import closed_form_validity, validity_attributes
from heapflow.scene.scene import SCHEMA, TOP_LEVEL
from heapflow.scene.schema import MAX_TEXT_CHARS

SMALL = {"numerics.nx": 20, "numerics.t_end": 100.0}
SMALL_ARGS = ("--set", "numerics.nx=20", "--set", "numerics.t_end=100")

# ---------------------------------------------------------------- 1. a resumed state beyond the scene


def _interrupted_part(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``r.nc.part``: the small lead run stopped by Ctrl-C after its snapshot at t = 20 s."""
    original = PDEEngine.snapshot

    def interrupting(self, t, fields, data, drained=None):
        if t >= 30.0 and not self.resumed:
            raise KeyboardInterrupt
        return original(self, t, fields, data, drained)

    monkeypatch.setattr(PDEEngine, "snapshot", interrupting)
    cut = run(load_scene("lead-beads", SMALL), tmp_path / "r.nc")
    assert cut.attrs["stop_reason"].startswith("interrupted")
    monkeypatch.setattr(PDEEngine, "snapshot", original)
    return tmp_path / "r.nc.part"


def _edit_last_state(part: Path, edit) -> None:
    """Change the last committed record's model_state and write its checksum anew: a valid record."""
    with netCDF4.Dataset(part, "a") as nc:
        k = int(np.asarray(nc["committed_records"][...])) - 1
        state = np.asarray(nc["model_state"][k], dtype=float).copy()
        edit(state)
        nc["model_state"][k] = state
        covers = str(nc["record_checksum"].getncattr("covers")).split()
        values = [np.asarray(nc[name][k], dtype=float) for name in covers[1:]]
        nc["record_checksum"][k] = _checksum(float(nc["t"][k]), values)


def _set(field: int, value: float, cell: int | None = 3):
    def edit(state: np.ndarray) -> None:
        if cell is None:
            state[field] += value
        else:
            state[field, cell] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "what"),
    [
        (_set(0, 1e300), "height 1e+300 m"),
        (_set(0, 1e300, cell=None), "height 1e+300 m"),  # the whole heap lifted: no gradient, 26 s to max_steps
        (_set(0, -1.0), "height -1 m"),
        (_set(1, 1e300), "energy 1e+300 m"),
        (_set(2, -1e300), "slope variable -1e+300 m"),
    ],
)
def test_resume_refuses_a_state_that_is_not_of_the_scene(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, edit, what: str
) -> None:
    part = _interrupted_part(tmp_path, monkeypatch)
    _edit_last_state(part, edit)
    start = time.monotonic()
    proc = cli("run", "lead-beads", "-o", "r.nc", "--quiet", *SMALL_ARGS, "--resume", cwd=tmp_path)
    elapsed = time.monotonic() - start
    proc.assert_refused("--resume: the partial file's snapshot at t = 20 s is not a state of this scene")
    assert what in proc.stderr and "from the source" in proc.stderr
    assert elapsed < 5.0  # measured 0.1 s in-process; before, 1.6 s to a failure or 26 s to max_steps
    assert part.exists() and not (tmp_path / "r.nc").exists()  # nothing lost


def test_resume_of_an_untouched_partial_file_still_runs(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _interrupted_part(tmp_path, monkeypatch)
    proc = cli("run", "lead-beads", "-o", "r.nc", "--quiet", *SMALL_ARGS, "--resume", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"source.position": "side"},
        {"cell.boundary": "open"},
        {"source.funnel": "fixed", "source.drop_height": 0.2},
        {"source.radius": 0.01},
        {"material.jump_law": "energy", "material.jump_growth": 0.5},
        {"material.gamma": 1.0},
        {"source.drop_height": 0.0},
    ],
)
def test_every_state_of_a_run_is_plausible(overrides: dict) -> None:
    """The bound refuses no state a run reaches (measured: heights to 0.05 of theirs, energies and slope
    variables up to 0.9 of their scales before the margin of 10)."""
    scene = load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 600.0, **overrides})
    engine = make_engine(scene)
    found: list[str] = []
    engine.run(lambda snap: found.append(implausible_state(scene, engine.model, snap.t, snap.state)))
    assert found and not any(found), [f for f in found if f]


# ---------------------------------------------------------------- 2. a profile with no relief

X = np.linspace(0.0005, 0.0995, 100)


def _profile(values: np.ndarray) -> xr.DataArray:
    return xr.DataArray(values, dims="x", coords={"x": X, "distance": ("x", X)})


@pytest.mark.parametrize(
    ("values", "fragment"),
    [
        (np.zeros(X.size), "no relief"),
        (np.full(X.size, 0.3), "no relief"),
        (0.3 + 1e-13 * np.sin(X), "no relief"),  # float rounding on a level surface
        (np.where(X > 0.05, np.nan, 0.1 - X), "non-finite"),
        (np.full(X.size, np.nan), "non-finite"),
        (np.where(X > 0.05, np.inf, 0.1 - X), "non-finite"),
    ],
)
def test_fit_refuses_a_profile_without_relief_or_with_nan(values: np.ndarray, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment) as caught:
        fit_profile(_profile(values))
    assert "\n" not in str(caught.value)


def test_fit_still_fits_a_shallow_heap() -> None:
    """1e-6 m of relief over 0.1 m, a millionth of a lab heap's, is still fitted."""
    fit = fit_profile(_profile(1e-6 * (1 - X / 0.1)))
    assert float(fit["theta_c"]) == pytest.approx(1e-5, rel=1e-3)


def test_heapflow_fit_refuses_a_level_profile(cli, tmp_path: Path) -> None:
    assert cli("steady", "lead-beads", "-o", "s.nc", "--set", "numerics.nx=20", cwd=tmp_path).returncode == 0
    with xr.open_dataset(tmp_path / "s.nc") as ds:
        level = ds.load()
    level["height"][:] = 0.0
    level.to_netcdf(tmp_path / "level.nc")
    cli("fit", "level.nc", cwd=tmp_path).assert_refused("no relief")


# ---------------------------------------------------------------- 3. text keys of any length

TEXT_KEYS = [key for key, spec in TOP_LEVEL.items() if spec.kind == "str" and spec.allowed.startswith("a string")]
TEXT_KEYS += [
    f"{section}.{key}"
    for section, specs in SCHEMA.items()
    for key, spec in specs.items()
    if spec.kind == "str" and spec.allowed.startswith("a string")
]


def test_the_text_keys_are_found() -> None:
    assert set(TEXT_KEYS) == {"title", "description"}  # the other string keys are choices or name lists


@pytest.mark.slow
def test_a_50_mb_description_is_refused() -> None:
    """The issue's 50 MB string (5 s to build and check; the default run checks 1 MB)."""
    with pytest.raises(SceneError, match="a string of 50000000 characters"):
        load_scene("lead-beads", {"description": "x" * 50_000_000})


@pytest.mark.parametrize("key", TEXT_KEYS)
def test_a_text_key_is_capped(cli, tmp_path: Path, key: str) -> None:
    size = 1_000_000  # a large one; the 50 MB in test_a_50_mb_description_is_refused (slow)
    with pytest.raises(SceneError, match=f"a string of {size} characters"):
        load_scene("lead-beads", {key: "x" * size})
    load_scene("lead-beads", {key: "x" * MAX_TEXT_CHARS})  # the limit itself is allowed
    proc = cli("steady", "lead-beads", "--set", f"{key}={'x' * (MAX_TEXT_CHARS + 1)}", cwd=tmp_path)
    proc.assert_refused(f"{key}: got")
    assert f"at most {MAX_TEXT_CHARS} characters" in proc.stderr and len(proc.stderr) < 400
    scene = tmp_path / "big.toml"
    scene.write_text(f'base = "lead-beads"\n{key} = "{"y" * 1_000_000}"\n', encoding="utf-8")
    cli("steady", str(scene), "-o", "big.nc", cwd=tmp_path).assert_refused(key)
    assert not (tmp_path / "big.nc").exists()


# ---------------------------------------------------------------- 4. a tiny Gamma


def test_a_tiny_gamma_says_why_its_deviation_is_large(cli, tmp_path: Path) -> None:
    """Gamma = 1e-12: xi_+ = 2e9 m, the closed form's relief in the cell 3.4e-12 m, the finite mobility's
    2.5e-5 m: deviation_from_analytic = 4.6e6 measures the mobility; the run and its file say so."""
    proc = cli(
        "run", "lead-beads", "-o", "g.nc", "--set", "material.gamma=1e-12", "--set", "numerics.nx=40", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert "closed form is no reference" in proc.stderr and "xi_+ = 2e+09 m" in proc.stderr
    assert "no reference here" in proc.stdout
    with xr.open_dataset(tmp_path / "g.nc") as ds:
        assert float(ds["deviation_from_analytic"]) > 1e5
        assert float(ds["deviation_from_finite_mobility"]) < 1e-3  # the run itself is right
        assert "closed form is no reference" in ds.attrs["warnings"]
    steady = cli("steady", "lead-beads", "-o", "s.nc", "--set", "material.gamma=1e-12", cwd=tmp_path)
    assert steady.returncode == 0 and "closed form is no reference" in steady.stderr


@pytest.mark.parametrize("scene", ["lead-beads", "glass-beads"])
def test_the_built_in_scenes_have_a_closed_form_reference(scene: str) -> None:
    assert closed_form_validity(load_scene(scene)) is None
    assert validity_attributes(load_scene(scene)) == {}


# ---------------------------------------------------------------- 5. every float key at the ends of float64

FLOAT_KEYS = [
    f"{section}.{key}" for section, specs in SCHEMA.items() for key, spec in specs.items() if spec.kind == "float"
]


def _extreme_cases() -> list[tuple[str, str]]:
    cases = []
    for key in FLOAT_KEYS:
        for value in ("1e308", "1e-308", "-1e308"):
            cases.append((key, value))
    return cases


def _check_outcome(proc, command: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr and "RuntimeWarning" not in proc.stderr, proc.stderr
    if proc.returncode == 2:
        assert len(lines) == 1 and lines[0].startswith("heapflow"), proc.stderr
    else:  # it worked (0), or a run the stepper cannot integrate stopped with one line (1)
        assert proc.returncode == 0 or (proc.returncode == 1 and command == "run"), proc.stderr
        assert all(line.startswith("heapflow") for line in lines), proc.stderr
        assert len([line for line in lines if "error" in line or "failed" in line]) <= 1, proc.stderr


@pytest.mark.parametrize(("key", "value"), _extreme_cases())
def test_steady_with_a_float_key_at_the_end_of_float64(cli, tmp_path: Path, key: str, value: str) -> None:
    proc = cli("steady", "lead-beads", "--set", f"{key}={value}", "--set", "numerics.nx=20", cwd=tmp_path)
    _check_outcome(proc, "steady")


@pytest.mark.parametrize(("key", "value"), _extreme_cases())
def test_run_with_a_float_key_at_the_end_of_float64(cli, tmp_path: Path, key: str, value: str) -> None:
    t_end = () if key == "numerics.t_end" else ("--set", "numerics.t_end=1")
    proc = cli(
        "run", "lead-beads", "--quiet", "--set", f"{key}={value}", "--set", "numerics.nx=20", *t_end, cwd=tmp_path
    )
    _check_outcome(proc, "run")


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("material.trap_energy", "1e308"),
        ("material.gamma", "1e308"),
        ("source.drop_height", "1e308"),
        ("cell.width", "1e308"),
    ],
)
def test_an_overflowing_steady_profile_is_refused_naming_its_key(cli, tmp_path: Path, key: str, value: str) -> None:
    proc = cli("steady", "lead-beads", "--set", f"{key}={value}", "--set", "numerics.nx=20", cwd=tmp_path)
    proc.assert_refused(f"{key}: got 1e+308: the steady profile is beyond float64")


@pytest.mark.parametrize(
    "key",
    [
        "material.trap_energy",
        "material.gamma",
        "source.drop_height",
        "source.flux",
        "dynamics.mobility",
        "dynamics.grain_speed",
        "numerics.flux_smoothing",
    ],
)
def test_an_overflowing_run_is_refused_before_it_starts(cli, tmp_path: Path, key: str) -> None:
    proc = cli("run", "lead-beads", "--quiet", "--set", f"{key}=1e308", "--set", "numerics.nx=20", cwd=tmp_path)
    proc.assert_refused(f"{key}: got 1e+308: the ")
    assert "beyond float64" in proc.stderr
    assert not any(tmp_path.iterdir())  # refused before any file is touched


# ---------------------------------------------------------------- 6. Ctrl-C during a sweep

SWEEP = [
    "sweep",
    "lead-beads",
    "-o",
    "s.nc",
    "--quiet",
    "--set",
    "numerics.nx=20",
    "--vary",
    "source.drop_height=0.02,0.03,0.04,0.05",
    "--workers",
    "2",
]


def _interrupt_sweep(cwd: Path, when, group: bool = False) -> tuple[int, float, str]:
    """Start the sweep, wait until ``when(cwd)`` holds, send SIGINT (to its process group, as a terminal's
    Ctrl-C does, with ``group``); (exit status, seconds to exit, stderr)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "heapflow", *SWEEP],
        cwd=cwd,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"},
        start_new_session=group,
    )
    deadline = time.monotonic() + 180
    while not when(cwd) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    sent = time.monotonic()
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT) if group else proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:  # a hang: the stacks of its threads (faulthandler) say where
        proc.send_signal(signal.SIGABRT)
        _, err = proc.communicate()
        return -1, math.inf, err
    return proc.returncode, time.monotonic() - sent, err


def _members_written(n: int):
    def when(cwd: Path) -> bool:
        store = cwd / "s.nc.members"
        return store.is_dir() and len(list(store.glob("member-*.nc"))) >= n

    return when


class _StartingUp:
    """While dask starts the cluster: ``seconds`` after the sweep wrote its member store's manifest (its first
    act once the scene is read; timed from the process's start, the signal fell before it on a machine whose
    imports took 2.7 s, where the sweep's members began 1.9 s after the manifest: measured, nx = 20)."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.start = seconds, None

    def __call__(self, cwd: Path) -> bool:
        if self.start is None:
            if not (cwd / "s.nc.members" / "sweep.json").exists():
                return False
            self.start = time.monotonic()
        return time.monotonic() - self.start > self.seconds


def _final_write(cwd: Path) -> bool:
    return any(p.name == "s.nc" or (p.name.startswith(".s.nc.") and p.name.endswith(".part")) for p in cwd.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("group", [False, True], ids=["to the process", "to its group"])
@pytest.mark.parametrize(
    "when",
    [
        lambda: _StartingUp(0.5),
        lambda: _StartingUp(1.0),
        lambda: _members_written(1),
        lambda: _members_written(3),
        lambda: _final_write,
    ],
    ids=["starting 0.5 s", "starting 1.0 s", "one member written", "three members written", "final write"],
)
def test_ctrl_c_during_a_sweep_exits_at_once(tmp_path: Path, when, group: bool) -> None:
    """Ctrl-C is held while the members run and looked at every 0.05 s; then the local cluster's workers are
    killed (their members are lost either way) and it closes at once.  Measured, 5 to 10 trials of each case: exit 130
    0.04 to 0.32 s after the signal while members run; in the final write the file is completed (exit 0, as a
    run's finish) within 0.36 to 0.82 s.  Before: exit within 0.3 to 3.6 s (a graceful close waits for the
    busy workers), once 10.4 s (Ctrl-C as the last member finished: the close it cut was left to distributed's
    atexit hook), once a hang in the final write, "Exception ignored" tracebacks from xarray's file cache, and,
    sent to the group as a terminal does, the workers' KeyboardInterrupt tracebacks in every trial (and, while the
    cluster started, in 3 of 10 trials with the workers spawned afresh: now they are forked from a server that
    ignores Ctrl-C; 40 trials over the first 3 s, none)."""
    when = when()  # each test its own (a start-up's clock starts at its first look)
    code, seconds, err = _interrupt_sweep(tmp_path, when, group)
    assert code in (0, 130), err
    assert seconds < (2.0 if when is _final_write else 1.0), (seconds, err)  # a factor 2.5 to 12 on the measured
    assert "Traceback" not in err and "IOLoop is closed" not in err, err
    if code == 130:
        assert err.strip().splitlines()[-1].startswith("heapflow: sweep interrupted"), err


@pytest.mark.parametrize(
    "numerical",
    [("material.jump_law=energy", "material.jump_growth=0.1"), ("source.radius=0.005",)],
    ids=["energy jumps", "funnel"],
)
@pytest.mark.parametrize(
    "extreme", ["material.trap_energy=1e308", "material.jump_length=1e-308", "material.gamma=1e308"]
)
def test_a_numerical_steady_profile_that_fails_on_an_extreme_key_is_refused(
    cli, tmp_path: Path, numerical: tuple[str, ...], extreme: str
) -> None:
    """The energy law's and the funnel's profiles (solve_ivp) raised RuntimeError or ValueError: a traceback."""
    sets = [arg for pair in numerical for arg in ("--set", pair)]
    proc = cli("steady", "lead-beads", "--set", extreme, *sets, "--set", "numerics.nx=20", cwd=tmp_path)
    proc.assert_refused(extreme.split("=")[0] + ": got")

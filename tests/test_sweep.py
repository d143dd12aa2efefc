"""Parameter sweeps on dask.distributed: values, members, the combined file, failures and resuming."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import OutputFileError, SceneError, load_scene, run
from heapflow.io.variables import VARIABLES
from heapflow.sweep import RESULTS, STATUS, combine, parse_vary, plan, store_path, sweep
from heapflow.sweep.member import MemberResult

#: Fast members: 20 cells reach the steady state in about 0.6 s of one core.
FAST = {"numerics.nx": 20}
#: A genuine failure, fast: grains landing from Z0 = 1e200 m (a valid scene) overflow scipy's BDF's Newton
#: matrix on the first step ("Factor is exactly singular", with numpy's overflow warning for the sweep to
#: keep; the default compiled bdf2 fails too, silently: tests/test_stability.py); Z0 = 5 cm runs.
#: (py-pde's implicit Euler at Z0 = 100 m fails too, "did not converge", but compiling its stepper
#: takes seconds on every worker.)
FAILING = {"numerics.nx": 20, "numerics.t_end": 50.0, "numerics.solver": "persistent-bdf"}
FAILING_VARY = {"source.drop_height": [0.05, 1e200]}


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """One two-worker LocalCluster for the module (it costs seconds to start, and its workers
    compile the kernels once); the sweeps reach it by address, as they would a remote one."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as local:
        yield local.scheduler_address


def heapflow(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "heapflow", *args], capture_output=True, text=True, cwd=cwd, timeout=timeout
    )


# --------------------------------------------------------------------------
# values and members, refused before anything starts
# --------------------------------------------------------------------------


def test_vary_values_are_read_like_set() -> None:
    assert parse_vary("source.drop_height=0.01,0.05") == ("source.drop_height", [0.01, 0.05])
    key, values = parse_vary("source.drop_height=0.01:0.14:14")
    assert key == "source.drop_height" and len(values) == 14
    np.testing.assert_allclose(values, np.arange(1, 15) / 100, rtol=1e-15)  # both ends included
    assert parse_vary("numerics.nx=20:100:5") == ("numerics.nx", [20, 40, 60, 80, 100])
    assert parse_vary("source.position=center,side") == ("source.position", ["center", "side"])
    assert parse_vary("engine=pde,automaton") == ("engine", ["pde", "automaton"])


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("numerics.nx=20:30:4", "numerics.nx: range 20:30:4 gives 20, 23.3333, 26.6667, 30, not all integers"),
        ("material.restitution=0.5,1.5", "material.restitution: got 1.5; allowed: a number with 0 < r < 1"),
        ("material.restitution=0.1:0.9:x", "material.restitution: got '0.1:0.9:x'; a range is start:stop:count"),
        ("material.restitutoin=0.5", "material.restitutoin: unknown key; allowed keys in [material]"),
        ("output.variables=height", "output.variables: cannot be varied"),
        ("source.drop_height", "--vary must look like KEY=v1,v2,..."),
        ("cell.boundary=walls,leaky", 'cell.boundary: got \'leaky\'; allowed: one of "walls", "open"'),
    ],
)
def test_bad_vary_is_one_line_naming_the_key(text: str, fragment: str) -> None:
    with pytest.raises(SceneError) as info:
        key, values = parse_vary(text)
        plan(load_scene("lead-beads"), {key: values})
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_every_member_is_validated_before_any_cluster(tmp_path: Path) -> None:
    """An odd nx is refused for a centre pour (one member of four), a value given twice, and a member too
    large to write: all before a cluster exists or a file is made (no scheduler is reachable here)."""
    scene = load_scene("lead-beads")
    nowhere = "tcp://127.0.0.1:9"
    cases = [
        ({"numerics.nx": [20, 21], "source.drop_height": [0.01, 0.02]}, "numerics.nx: got 21; must be even"),
        ({"source.drop_height": [0.01, 0.01]}, "source.drop_height: value 0.01 given twice"),
        ({"output.max_bytes": [4e9, 1e3]}, "output.interval: the run would write up to"),
        ({"numerics.nx": [20.5]}, "numerics.nx: got 20.5"),
    ]
    for vary, fragment in cases:
        with pytest.raises(SceneError, match=fragment):
            sweep(scene, vary, tmp_path / "s.nc", scheduler=nowhere)
    assert list(tmp_path.iterdir()) == []


def test_members_without_a_common_grid_keep_their_scalars_only() -> None:
    scene = load_scene("lead-beads")
    values, members = plan(scene, {"numerics.nx": [20, 40]})
    results = {
        m.flat: MemberResult(
            "done",
            "",
            1.0,
            "steady",
            dict.fromkeys(RESULTS, 1.0),
            np.arange(m.scene.numerics.nx, dtype=float),
            np.arange(m.scene.numerics.nx, dtype=float),
            np.zeros(m.scene.numerics.nx),
        )
        for m in members
    }
    ds = combine(scene, values, members, results)
    assert "steady_shape" not in ds and "x" not in ds.dims
    assert ds.attrs["steady_shape"].startswith("left out")
    assert ds["numerics_nx"].dtype.kind == "i" and ds["numerics_nx"].attrs["units"] == "1"
    pending = combine(scene, values, members, {})
    assert (pending["status"] == STATUS["pending"]).all() and np.isnan(pending["translation_speed"]).all()


# --------------------------------------------------------------------------
# sweeps on the cluster
# --------------------------------------------------------------------------

SWEEP = {"source.drop_height": [0.02, 0.05], "material.restitution": [0.5, 0.6]}


@pytest.fixture(scope="module")
def four_members(cluster: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "sweep.nc"
    sweep(load_scene("lead-beads", FAST), SWEEP, path, scheduler=cluster, progress=False)
    return path


def test_four_member_sweep_gives_the_numbers_of_four_single_runs(four_members: Path) -> None:
    """Same code, same solver, same scene on a worker: deterministic, so the numbers agree to
    round-off (measured: bit for bit); rtol 1e-12 leaves room for a worker's different CPU."""
    with xr.open_dataset(four_members) as ds:
        assert ds["status"].dims == ("source_drop_height", "material_restitution")
        assert ds.sizes["source_drop_height"] == 2 and ds.sizes["material_restitution"] == 2
        assert (ds["status"] == STATUS["done"]).all() and (ds["message"] == "").all()
        for z0 in SWEEP["source.drop_height"]:
            for r in SWEEP["material.restitution"]:
                single = run(load_scene("lead-beads", {**FAST, "source.drop_height": z0, "material.restitution": r}))
                member = ds.sel(source_drop_height=z0, material_restitution=r)
                for name in RESULTS:
                    np.testing.assert_allclose(float(member[name]), float(single[name]), rtol=1e-12, err_msg=name)
                np.testing.assert_allclose(member["steady_shape"], single["steady_shape"], rtol=1e-12, atol=1e-15)
                np.testing.assert_array_equal(ds["x"], single["x"])
                assert str(member["stop_reason"].item()) == single.attrs["stop_reason"]
                scene = load_scene("lead-beads", {**FAST, "source.drop_height": z0, "material.restitution": r})
                coarse = check_against_independent_values(member, scene)
        # and that deviation is the grid's: halving dx divides it by 2^p, p the observed order, 1.78 to 1.91
        # between 20 and 40 cells for these members (1.85 for this one); a wrong model would leave an
        # offset that does not shrink with dx.  One run at 40 cells (0.5 s)
        fine_scene = scene.with_overrides({"numerics.nx": 40})
        fine = deviation_from_the_steady_odes(run(fine_scene), fine_scene)
        assert 1.6 < np.log2(coarse / fine) < 2.2
    assert not store_path(four_members).exists()  # every member done: the store is gone


def check_against_independent_values(member: xr.Dataset, scene) -> float:
    """A sweep member against what does not come from heapflow: the rise speed W / width, the mass W t, and
    the steady shape against the steady ODEs integrated by scipy (tests/test_run.py's solve_ivp profile).

    * speed: the fitted speed is the rise of the mean height, W t / width to the mass round-off (a few
      1e-15 of W t) over a 30 s window at t ~ 1300 s: ~1e-13 estimated (measured at most 3.4e-14); bound 5e-13;
    * mass: round-off, eps sqrt(N) for the ~1e4 right-hand sides of a 20-cell run, 2e-14 (measured at most
      1.2e-14 in the stability runs); bound 5e-14;
    * shape: at 20 cells the grid's second-order error, 7.4e-3 (100 / 20)^2 = 0.185 of the relief (from
      7.4e-3 at nx = 100, docs/model.md); measured 0.15 to 0.19 for these four members; bound 1.5 times the
      estimate, and above a fifth of it (the difference is the grid's, not zero by a shared mistake).

    Returns the shape's deviation.
    """
    c = scene.source.flux / scene.cell.width
    assert abs(float(member["translation_speed"]) / c - 1) < 5e-13
    assert float(member["mass_balance_error"]) < 5e-14
    deviation = deviation_from_the_steady_odes(member, scene)
    estimate = 7.4e-3 * (100 / scene.numerics.nx) ** 2
    assert 0.2 * estimate < deviation < 1.5 * estimate
    return deviation


def deviation_from_the_steady_odes(ds: xr.Dataset, scene) -> float:
    """max |steady_shape - profile| / relief, both means removed, against tests/test_run.py's solve_ivp
    integration of the steady ODEs at the scene's mobility (centre pour: distance |x - width / 2|)."""
    from test_run import finite_mobility_profile

    shape = ds["steady_shape"].values
    predicted = finite_mobility_profile(scene, np.abs(ds["x"].values - scene.cell.width / 2))
    a, b = shape - shape.mean(), predicted - predicted.mean()
    return float(np.max(np.abs(a - b)) / (b.max() - b.min()))


def test_sweep_file_schema(four_members: Path) -> None:
    with xr.open_dataset(four_members) as ds:
        z0 = ds["source_drop_height"]
        assert z0.attrs["units"] == "m" and "fall height Z0" in z0.attrs["long_name"]
        assert "source.drop_height" in z0.attrs["comment"] and "_FillValue" not in z0.encoding
        assert ds["material_restitution"].attrs["units"] == "1"
        status = ds["status"]
        assert list(status.attrs["flag_values"]) == [0, 1, 2] and status.attrs["flag_meanings"] == "pending done failed"
        assert "units" not in status.attrs
        for var in ds.variables:
            if var not in ("source_drop_height", "material_restitution"):
                assert var in VARIABLES and ds[var].attrs["long_name"] == VARIABLES[str(var)].long_name
        assert ds.attrs["product"] == "sweep" and ds.attrs["members_done"] == "4"
        assert ds.attrs["sweep_keys"] == "source.drop_height, material.restitution"
        assert load_scene("lead-beads", FAST).to_toml() == ds.attrs["scene"]  # the scene the values vary


def test_sweep_file_is_cf_clean(four_members: Path) -> None:
    pytest.importorskip("compliance_checker", reason="compliance-checker runs in `tox -e cf`")
    beside = Path(sys.executable).parent / "cchecker.py"
    checker = str(beside) if beside.is_file() else shutil.which("cchecker.py")
    assert checker
    proc = subprocess.run([checker, "-t", "cf:1.11", "-c", "strict", str(four_members)], capture_output=True, text=True)
    assert proc.returncode == 0 and "All tests passed!" in proc.stdout, proc.stdout


def test_rerun_of_a_finished_sweep_runs_nothing_and_another_is_refused(four_members: Path) -> None:
    nowhere = "tcp://127.0.0.1:9"  # nothing listens: connecting would fail
    before = four_members.stat().st_mtime_ns
    ds = sweep(load_scene("lead-beads", FAST), SWEEP, four_members, scheduler=nowhere, progress=False)
    assert int(ds.attrs["members_done"]) == 4 and four_members.stat().st_mtime_ns == before
    with pytest.raises(OutputFileError, match="holds another sweep"):
        sweep(load_scene("lead-beads", FAST), {"source.drop_height": [0.02]}, four_members, scheduler=nowhere)
    with pytest.raises(OutputFileError, match="holds another sweep"):
        sweep(load_scene("lead-beads", {"numerics.nx": 40}), SWEEP, four_members, scheduler=nowhere)


def test_a_failing_member_is_recorded_and_a_rerun_skips_what_is_done(cluster: str, tmp_path: Path) -> None:
    path = tmp_path / "f.nc"
    scene = load_scene("lead-beads", FAILING)
    ds = sweep(scene, FAILING_VARY, path, scheduler=cluster, progress=False)
    good, bad = ds.isel(source_drop_height=0), ds.isel(source_drop_height=1)
    assert int(good["status"]) == STATUS["done"] and good["message"].item() == ""
    # round-off of its 1256 right-hand sides: eps sqrt(1256) = 7.9e-15 estimated, 4.4e-15 measured; bound 2e-14
    assert good["stop_reason"].item() == "Reached final time" and float(good["mass_balance_error"]) < 2e-14
    assert int(bad["status"]) == STATUS["failed"] and bad["stop_reason"].item() == ""
    assert bad["message"].item().startswith("RunError: failed at t = 0 s: Factor is exactly singular")
    assert "RuntimeWarning: overflow" in bad["message"].item()  # what its worker warned, kept with it
    assert np.isnan(float(bad["mass_balance_error"]))
    assert ds.attrs["members_done"] == "1" and ds.attrs["members_failed"] == "1"
    # the store is kept for a rerun: the done member is skipped, the failed one tried again
    store = store_path(path)
    done_file, failed_file = store / "member-000000.nc", store / "member-000001.nc"
    stamps = done_file.stat().st_mtime_ns, failed_file.stat().st_mtime_ns
    time.sleep(0.01)
    again = sweep(scene, FAILING_VARY, path, scheduler=cluster, progress=False)
    assert done_file.stat().st_mtime_ns == stamps[0] and failed_file.stat().st_mtime_ns != stamps[1]
    assert float(again["member_wall_time"][0]) == float(ds["member_wall_time"][0])  # read back, not rerun
    assert int(again["status"][1]) == STATUS["failed"]
    xr.testing.assert_equal(again.drop_vars("member_wall_time"), ds.drop_vars("member_wall_time"))
    assert {**again.attrs, "history": ""} == {**ds.attrs, "history": ""}  # the history's time stamp moves on


def test_snapshots_keep_each_members_run_file_and_without_a_path_nothing_is_written(
    cluster: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from heapflow.sweep import SweepError

    scene = load_scene("lead-beads", {"numerics.nx": 20, "numerics.t_end": 30.0})
    path = tmp_path / "s.nc"
    ds = sweep(scene, {"material.gamma": [0.1, 0.2]}, path, scheduler=cluster, progress=False, snapshots=True)
    assert (ds["status"] == STATUS["done"]).all()
    for flat in (0, 1):
        with xr.open_dataset(store_path(path) / f"run-{flat:06d}.nc") as member_run:
            assert member_run.sizes["t"] == 4 and "height" in member_run
    with pytest.raises(SweepError, match="give a path"):
        sweep(scene, {"material.gamma": [0.1]}, scheduler=cluster, snapshots=True)
    monkeypatch.chdir(tmp_path / "..")
    before = sorted(p.name for p in Path().iterdir())
    mem = sweep(scene, {"material.gamma": [0.1]}, scheduler=cluster, progress=False)
    assert (
        float(mem["mass_balance_error"][0]) == float(ds["mass_balance_error"][0]) and mem["steady_shape"].isnull().all()
    )
    assert sorted(p.name for p in Path().iterdir()) == before


# --------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------


def test_cli_sweep_on_two_local_workers(cli, tmp_path: Path) -> None:
    """`--workers 2` starts its own LocalCluster; --quiet prints nothing on success (in-process through
    heapflow.cli.main, the `cli` fixture of tests/conftest.py, as are the other CLI tests but the slow one)."""
    proc = cli(
        "sweep",
        "lead-beads",
        "--set",
        "numerics.nx=20",
        "--set",
        "numerics.t_end=50",
        "--vary",
        "material.gamma=0.1,0.2",
        "--workers",
        "2",
        "--quiet",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    with xr.open_dataset(tmp_path / "lead-beads-sweep.nc") as ds:
        assert list(ds["material_gamma"].values) == [0.1, 0.2] and (ds["status"] == 1).all()
        assert "heapflow sweep lead-beads --set numerics.nx=20" in ds.attrs["history"]
    shown = cli("show", "lead-beads-sweep.nc", cwd=tmp_path)
    assert shown.returncode == 0 and "sweep      2 members over material_gamma (2): 2 done, 0 failed" in shown.stdout


def test_cli_sweep_with_a_failed_member_exits_1(cli, cluster: str, tmp_path: Path) -> None:
    sets = [a for key, value in FAILING.items() for a in ("--set", f"{key}={value}")]
    proc = cli(
        "sweep", "lead-beads", *sets, "--vary", "source.drop_height=0.05,1e200", "-o", "f.nc",
        "--scheduler", cluster, "--quiet", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0] == "heapflow: sweep: 1 of 2 members failed (status, message in f.nc):"
    assert lines[1].startswith("  source_drop_height=1e+200: RunError: failed at t = 0 s: Factor is exactly singular")
    assert len(lines) == 2  # the workers' warnings are kept in the message, not printed
    assert (tmp_path / "f.nc").is_file() and (tmp_path / "f.nc.members").is_dir()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("--vary", "numerics.nx=20:30:4"), "not all integers"),
        (("--vary", "material.restitution=0.5,1.5"), "material.restitution: got 1.5"),
        (("--vary", "frobnicate.x=1"), "frobnicate.x: unknown section"),
        (("--vary", "numerics.nx=20,21"), "numerics.nx: got 21; must be even"),
        (("--vary", "numerics.nx=20", "--vary", "numerics.nx=40"), "given twice in --vary"),
        (("--vary", "numerics.nx=20", "--set", "numerics.nx=40"), "given both in --set and --vary"),
        (("--vary", "numerics.nx=20", "--workers", "2", "--scheduler", "tcp://x:1"), "not allowed with argument"),
        (("--vary", "numerics.nx=20", "--workers", "0"), "--workers: got '0'; allowed: an integer >= 1"),
        ((), "the following arguments are required: --vary"),
        pytest.param(  # waits out the 10 s connect timeout
            ("--vary", "numerics.nx=20", "--scheduler", "tcp://127.0.0.1:9"),
            "--scheduler tcp://127.0.0.1:9: cannot connect",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_cli_sweep_bad_input_one_line_exit_2(cli, tmp_path: Path, args: tuple[str, ...], fragment: str) -> None:
    proc = cli("sweep", "lead-beads", *args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heapflow") and fragment in lines[0], proc.stderr
    assert not (tmp_path / "lead-beads-sweep.nc.members").exists()


@pytest.mark.slow
def test_cli_interrupted_sweep_keeps_finished_members_and_continues(cluster: str, tmp_path: Path) -> None:
    """Ctrl-C once the quick member is written: exit 130, its file kept; the same command again
    reads it back instead of running it, and completes the sweep (about 25 s; `tox -e slow`).  The other
    member has 1600 cells (3.5 s warm), so the quick one's file is there for seconds before the sweep ends:
    with 200 cells (0.3 s) a faster step control once finished the whole sweep, and removed its members'
    folder, between two polls."""
    args = ["sweep", "lead-beads", "--vary", "numerics.nx=20,1600", "-o", "s.nc", "--scheduler", cluster, "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "heapflow", *args], cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    first = tmp_path / "s.nc.members" / "member-000000.nc"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert first.exists(), proc.stderr.read() if proc.stderr else ""
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "sweep interrupted; the finished members are kept in s.nc.members" in err
    assert not (tmp_path / "s.nc").exists() and not (tmp_path / "s.nc.members" / "member-000001.nc").exists()
    with xr.open_dataset(first) as member:
        wall = float(member.attrs["wall_time_seconds"])
    again = heapflow(*args, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    with xr.open_dataset(tmp_path / "s.nc") as ds:
        assert (ds["status"] == 1).all() and "steady_shape" not in ds  # two grids: scalars only
        assert float(ds["member_wall_time"][0]) == wall  # read back from its file, not run again
    assert not (tmp_path / "s.nc.members").exists()

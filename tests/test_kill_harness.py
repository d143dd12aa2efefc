"""The SIGKILL harness (issue 17): `heapflow run` killed by SIGKILL in every phase of its write path, then
the same command with `--resume`, and nothing else, ends on the uninterrupted run's result.

The phases: start-up (before the partial file exists), just after the partial file is made, while numba
compiles into an empty cache (the rerun uses the half-written cache), mid-run at three sizes, between a
record's data and its commit, while a solver checkpoint is written, during abandon()'s update of
stop_reason, after the final file is written to its temporary, and between its rename and the removal of
the partial file.  The kills at a named place are the fault points of `heapflow.io.faults`
(HEAPFLOW_FAULT); the others are timed.

Every rerun ends on the uninterrupted run's snapshot times and its steady shape to 1e-9 of the relief
(measured: identical, bit for bit).  A rerun from the middle goes on from the solver checkpoint kept
beside the partial file (`.r.nc.checkpoint`, the BDF2 loop's whole state at a snapshot, written at most
once a second): it recomputes the few records after the checkpoint exactly as they were, so even the
step at which the steady state is confirmed is the same.  All in tox -e slow.
"""

from __future__ import annotations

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
from helpers import wait_for_snapshots

from heapflow import load_scene, run
from heapflow.io.netcdf import BOOKKEEPING, STOP_REASON_LENGTH

pytestmark = pytest.mark.slow

SIZES = (20, 100, 400)


def command(nx: int, *extra: str) -> list[str]:
    """The command every phase kills and then reruns with --resume."""
    args = ["run", "lead-beads", "-o", "r.nc", "--quiet", "--set", f"numerics.nx={nx}", *extra]
    return [sys.executable, "-m", "heapflow", *args]


def start(cwd: Path, nx: int, fault: str | None = None, cache: Path | None = None) -> subprocess.Popen[str]:
    env = dict(os.environ)
    env.pop("HEAPFLOW_FAULT", None)
    if fault is not None:
        env["HEAPFLOW_FAULT"] = fault
    if cache is not None:
        env["HEAPFLOW_CACHE_DIR"] = str(cache)
    return subprocess.Popen(
        command(nx), cwd=cwd, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )  # fmt: skip


def killed(proc: subprocess.Popen[str]) -> None:
    """SIGKILL ``proc`` (if it has not died by SIGKILL already) and reap it."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.returncode


def died_at_its_fault_point(proc: subprocess.Popen[str], timeout: float = 120.0) -> None:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    assert proc.returncode == -signal.SIGKILL, err


def resumed(cwd: Path, nx: int, cache: Path | None = None) -> subprocess.CompletedProcess[str]:
    """The rerun: the same command with --resume."""
    env = {k: v for k, v in os.environ.items() if k != "HEAPFLOW_FAULT"}
    if cache is not None:
        env["HEAPFLOW_CACHE_DIR"] = str(cache)
    proc = subprocess.run(command(nx, "--resume"), cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) <= 1, proc.stderr
    return proc


_REFERENCES: dict[int, xr.Dataset] = {}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory):
    """``reference(nx)``: the uninterrupted run at ``nx`` cells, computed once per module."""

    def get(nx: int) -> xr.Dataset:
        if nx not in _REFERENCES:
            folder = tmp_path_factory.mktemp(f"reference{nx}")
            _REFERENCES[nx] = run(load_scene("lead-beads", {"numerics.nx": nx}), folder / "r.nc")
        return _REFERENCES[nx]

    return get


def assert_same_result(folder: Path, reference: xr.Dataset) -> float:
    """The rerun's file against the uninterrupted run: the same snapshot times, the steady shape to 1e-9
    of the relief (the gap relative to the relief is returned).  Nothing of the write path is left
    behind (partial file, temporary, lock or checkpoint)."""
    with xr.open_dataset(folder / "r.nc") as done:
        np.testing.assert_array_equal(done["t"].values, reference["t"].values)
        relief = float(reference["steady_shape"].max())
        gap = float(np.abs(done["steady_shape"].values - reference["steady_shape"].values).max()) / relief
        assert gap <= 1e-9, gap
        reason = done.attrs["stop_reason"]
        assert reason.startswith("steady") and reason == reason.rstrip()  # not the partial file's padded one
        for name in BOOKKEEPING:
            assert name not in done.variables
    assert sorted(p.name for p in folder.iterdir()) == ["r.nc"]  # no .part, temporary, lock or checkpoint left
    return gap


def committed(part: Path) -> int:
    with netCDF4.Dataset(part) as nc:
        return int(nc["committed_records"][...])


def test_killed_at_start_up_before_the_partial_file_exists(tmp_path: Path, reference) -> None:
    proc = start(tmp_path, 20)
    time.sleep(0.2)  # importing heapflow takes longer
    killed(proc)
    assert not (tmp_path / "r.nc.part").exists()
    proc2 = resumed(tmp_path, 20)
    assert "nothing to resume at 'r.nc.part': starting the run" in proc2.stderr
    assert_same_result(tmp_path, reference(20))


def test_killed_just_after_the_partial_file_is_made(tmp_path: Path, reference) -> None:
    died_at_its_fault_point(start(tmp_path, 20, fault="part-created"))
    assert committed(tmp_path / "r.nc.part") == 0
    resumed(tmp_path, 20)
    assert_same_result(tmp_path, reference(20))


def test_killed_while_numba_compiles_into_an_empty_cache(tmp_path: Path, reference) -> None:
    cache = tmp_path / "cache"
    run_dir = tmp_path / "run"
    cache.mkdir()
    run_dir.mkdir()
    proc = start(run_dir, 20, cache=cache)
    deadline = time.monotonic() + 120
    while not any(p.is_file() for p in cache.rglob("*")):  # the first entry written: more are being compiled
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    killed(proc)
    part = run_dir / "r.nc.part"
    assert not part.exists() or committed(part) == 0  # killed before the first snapshot
    torn = sorted(cache.rglob("*.nbc"))[:1]  # and an entry cut short, as a kill inside its write would leave
    for entry in torn:
        entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    resumed(run_dir, 20, cache=cache)
    assert_same_result(run_dir, reference(20))


@pytest.mark.parametrize(("nx", "after"), [(20, 30), (100, 60), (400, 90)])
def test_killed_mid_run(tmp_path: Path, reference, nx: int, after: int) -> None:
    proc = start(tmp_path, nx)
    wait_for_snapshots(tmp_path / "r.nc.part", after, proc)
    killed(proc)
    assert not (tmp_path / "r.nc").exists()
    resumed(tmp_path, nx)
    assert_same_result(tmp_path, reference(nx))


def test_killed_between_a_records_data_and_its_commit(tmp_path: Path, reference) -> None:
    died_at_its_fault_point(start(tmp_path, 100, fault="record-uncommitted@40"))
    part = tmp_path / "r.nc.part"
    with netCDF4.Dataset(part) as nc:  # the record's time is there, its commit is not
        assert int(nc["committed_records"][...]) == 40 and float(nc["t"][40]) == float(reference(100)["t"][40])
    resumed(tmp_path, 100)
    assert_same_result(tmp_path, reference(100))


def test_killed_while_a_solver_checkpoint_is_written(tmp_path: Path, reference) -> None:
    """The first checkpoint is written at the first snapshot, the next a second later: killed with the
    second in its temporary, the first stays and the resume goes on from its record.  nx = 1600, a run of
    about 3 s (nx = 400 has taken under a second since b860b4f: it finished before a second checkpoint)."""
    died_at_its_fault_point(start(tmp_path, 1600, fault="checkpoint-written@1"))
    assert (tmp_path / ".r.nc.checkpoint").is_file() and committed(tmp_path / "r.nc.part") > 1
    assert list(tmp_path.glob(".r.nc.*.part"))  # the second, never renamed
    resumed(tmp_path, 1600)
    assert_same_result(tmp_path, reference(1600))


def test_killed_while_abandon_updates_the_stop_reason(tmp_path: Path, reference) -> None:
    proc = start(tmp_path, 100, fault="abandon")
    part = tmp_path / "r.nc.part"
    wait_for_snapshots(part, 20, proc)
    proc.send_signal(signal.SIGTERM)  # the clean stop, killed inside it
    died_at_its_fault_point(proc)
    with netCDF4.Dataset(part) as nc:
        assert len(nc.getncattr("stop_reason").encode()) == STOP_REASON_LENGTH
        assert int(nc["committed_records"][...]) >= 20
    resumed(tmp_path, 100)
    assert_same_result(tmp_path, reference(100))


def test_killed_with_the_final_file_written_to_its_temporary(tmp_path: Path, reference) -> None:
    died_at_its_fault_point(start(tmp_path, 20, fault="final-written"))
    assert not (tmp_path / "r.nc").exists() and list(tmp_path.glob(".r.nc.*.part"))
    resumed(tmp_path, 20)
    assert_same_result(tmp_path, reference(20))


def test_killed_between_the_rename_and_the_removal_of_the_partial_file(tmp_path: Path, reference) -> None:
    died_at_its_fault_point(start(tmp_path, 20, fault="renamed"))
    assert (tmp_path / "r.nc").is_file() and (tmp_path / "r.nc.part").is_file()
    proc = resumed(tmp_path, 20)
    assert "'r.nc' is a finished run; nothing to resume (removed the leftover 'r.nc.part')" in proc.stderr
    assert_same_result(tmp_path, reference(20))

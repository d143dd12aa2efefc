"""The write path of a run's output (issue 17): the partial file is append-only, each record is
committed after its fields and time, and every in-between state a kill, a full disk or a damaged
file can leave is recognised by the next run or ``--resume``, which ends on the uninterrupted result."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import netCDF4
import numpy as np
import pytest
import xarray as xr

from heapflow import OutputFileError, load_scene, open_output, run
from heapflow.io import sink as sink_module

NX = 20
SCENE = {"numerics.nx": NX}
ARGS = ("run", "lead-beads", "-o", "run.nc", "--quiet", "--set", f"numerics.nx={NX}")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> xr.Dataset:
    return run(load_scene("lead-beads", SCENE), tmp_path_factory.mktemp("full") / "run.nc")


def same_result(path: Path, reference: xr.Dataset, rtol: float = 1e-9) -> None:
    """The finished file holds the uninterrupted run's snapshot times and steady shape (1e-9 of the
    relief).  A run resumed without a solver checkpoint of its last intact record (``rtol`` given: a
    truncated file) restarts its integrator there: the same solution to the tolerances (rtol 1e-6;
    measured 5e-9 to 1.3e-8 of the relief), steadiness confirmed within a few snapshots."""
    with xr.open_dataset(path) as done:
        if rtol == 1e-9:
            np.testing.assert_array_equal(done["t"].values, reference["t"].values)
        else:
            common = min(done.sizes["t"], reference.sizes["t"])
            np.testing.assert_array_equal(done["t"].values[:common], reference["t"].values[:common])
            assert abs(done.sizes["t"] - reference.sizes["t"]) <= 10
        relief = float(reference["steady_shape"].max() - reference["steady_shape"].min())
        gap = float(np.abs(done["steady_shape"].values - reference["steady_shape"].values).max())
        assert gap <= rtol * relief, gap / relief
        for name in sink_module.BOOKKEEPING:
            assert name not in done.variables
    assert not path.with_name(path.name + ".part").exists()
    assert not list(path.parent.glob(f".{path.name}.*.part"))  # no stray temporary


RAISED: list[BaseException] = []


def killed_at_finish(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, error: BaseException) -> Path:
    """A run whose final write fails after the partial file is closed, leaving a stray temporary;
    the error it raised is kept as ``RAISED[0]``."""
    path = tmp_path / "run.nc"

    def failing(ds: xr.Dataset, target: Any) -> Path:
        (tmp_path / ".run.nc.k1ll3d.part").write_bytes(b"half a netCDF4 file")
        raise error

    with monkeypatch.context() as patch:
        patch.setattr(sink_module, "write_netcdf", failing)
        with pytest.raises((type(error), OutputFileError)) as caught:
            run(load_scene("lead-beads", SCENE), path)
    RAISED[:] = [caught.value]
    assert not path.exists() and (tmp_path / "run.nc.part").is_file()
    return path


def test_a_kill_during_the_finish_leaves_a_part_that_resumes(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    with netCDF4.Dataset(tmp_path / "run.nc.part") as nc:  # append-only: no derived variable was added
        assert "steady_shape" not in nc.variables and "mass_balance_error" not in nc.variables
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    same_result(path, uninterrupted)


def test_a_full_disk_at_the_finish_is_one_line_and_resumes(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, OSError(28, "No space left on device"))
    assert isinstance(RAISED[0], OutputFileError)
    message = str(RAISED[0])
    assert "run.nc'" in message and "No space left on device" in message and "run.nc.part" in message
    assert "resume=True" in message and "--resume" in RAISED[0].cli_message() and len(message.splitlines()) == 1
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    same_result(path, uninterrupted)


def test_a_truncated_part_resumes_from_its_last_intact_snapshot(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    part = tmp_path / "run.nc.part"
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 3])  # never a restart from the zeros read past the end
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "read back intact" in resumed.stderr and len(resumed.stderr.strip().splitlines()) == 1
    # the checkpoint beside it is of a record cut off: the solver starts afresh from the last intact record
    same_result(path, uninterrupted, rtol=1e-5)
    with xr.open_dataset(path) as done:
        assert float(done.attrs["resumed_at"].split()[0]) < float(uninterrupted["t"][-1]) / 2


def test_a_part_cut_to_its_header_is_refused_in_one_line(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    part = tmp_path / "run.nc.part"
    with netCDF4.Dataset(part) as nc:
        first = nc["t"][:].size
    part.write_bytes(part.read_bytes()[:4096])
    proc = cli(*ARGS, "--resume", cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("heapflow: error: --resume") and len(proc.stderr.strip().splitlines()) == 1
    assert first > 0


def test_a_record_whose_fields_never_reached_the_disk_does_not_count(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    with netCDF4.Dataset(tmp_path / "run.nc.part", "a") as nc:  # the time (and commit) there, not the fields
        k = int(nc["t"][:].size) - 40
        nc["model_state"][k:, ...] = 0.0
        nc["height"][k:, :] = 0.0
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert f"only the first {k} of" in resumed.stderr
    same_result(path, uninterrupted)


def test_a_leftover_part_beside_the_finished_file_is_removed(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    part = tmp_path / "run.nc.part"
    shutil.copy(part, tmp_path / "saved")
    assert cli(*ARGS, "--resume", cwd=tmp_path).returncode == 0
    before = path.read_bytes()
    shutil.copy(tmp_path / "saved", part)  # killed between the rename and the removal of the .part
    proc = cli(*ARGS, "--resume", cwd=tmp_path)  # a finished run: --resume succeeds, and says so
    assert proc.returncode == 0 and "is a finished run" in proc.stderr and "removed the leftover" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not part.exists() and path.read_bytes() == before
    again = cli(*ARGS, "--resume", cwd=tmp_path)  # and without the leftover
    assert again.returncode == 0 and "is a finished run; nothing to resume" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1 and path.read_bytes() == before
    shutil.copy(tmp_path / "saved", part)
    plain = cli(*ARGS, cwd=tmp_path)
    assert plain.returncode == 2 and "exists; pass --overwrite" in plain.stderr and not part.exists()
    same_result(path, uninterrupted)


def test_a_part_with_derived_variables_of_an_older_heapflow_resumes(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    path = killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    with netCDF4.Dataset(tmp_path / "run.nc.part", "a") as nc:  # what the old finish() added before it was killed
        nc.createVariable("mass_balance_error", "f8", ())[...] = 1.0
        nc.createVariable("steady_shape", "f8", ("x",))[:] = 0.0
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    same_result(path, uninterrupted)


def test_a_part_with_no_snapshot_is_started_over(cli, tmp_path: Path, uninterrupted: xr.Dataset) -> None:
    from heapflow.engines import make_engine
    from heapflow.io import SnapshotFile, global_attributes

    scene = load_scene("lead-beads", SCENE)
    engine = make_engine(scene)
    for extra in ((), ("--resume",)):
        attrs = global_attributes(scene, "t", "run")
        SnapshotFile(tmp_path / "run.nc", attrs, engine.grid, engine.names, engine.state_shape).close()
        proc = cli(*ARGS, *extra, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        same_result(tmp_path / "run.nc", uninterrupted)
        (tmp_path / "run.nc").unlink()


def test_a_full_disk_mid_run_is_one_line_and_resumes(cli, tmp_path: Path, uninterrupted: xr.Dataset) -> None:
    command = f"ulimit -f 30; exec {sys.executable} -m heapflow {' '.join(ARGS)}"
    proc = subprocess.run(["bash", "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "'run.nc.part': cannot be written (File too large)" in lines[0], proc.stderr
    resumed = cli(*ARGS, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    # from the solver checkpoint of an intact record (the one the full disk refused is never renamed into
    # place): the uninterrupted run's numbers
    same_result(tmp_path / "run.nc", uninterrupted)


def test_a_second_writer_of_the_same_output_is_refused_in_one_line(cli, tmp_path: Path) -> None:
    """Two runs to the same -o used to mix: one exited 0 with the other's scene in the file, the other failed
    with a traceback.  The writer holds an fcntl lock; here the test holds it, as a running run would."""
    import fcntl

    from heapflow.io.sink import lock_path

    holder = open(lock_path(tmp_path / "r.nc"), "w")
    fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        refused = cli("run", "lead-beads", "-o", "r.nc", "--quiet", "--set", "numerics.nx=20", cwd=tmp_path)
        refused.assert_refused("another heapflow process is writing it")
        assert not (tmp_path / "r.nc.part").exists() and not (tmp_path / "r.nc").exists()
    finally:
        holder.close()
    done = cli("run", "lead-beads", "-o", "r.nc", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50",
               cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.nc"]  # no lock file left behind


def test_each_commit_is_fsynced_and_so_is_the_final_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Dataset.sync() only hands the records to the OS: a power cut could lose a commit the run went on
    from.  Each record is fsynced before its commit and after it, the final file before its rename and
    the folder after it."""
    synced: list[str] = []
    fsync = os.fsync

    def recording(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", recording)
    ds = run(load_scene("lead-beads", {**SCENE, "numerics.t_end": 50.0}), tmp_path / "run.nc")
    records = ds.sizes["t"]
    part = str(tmp_path / "run.nc.part")
    temporaries = [name for name in synced if Path(name).name.startswith(".run.nc.") and name.endswith(".part")]
    assert synced.count(part) >= 2 * records, synced
    assert temporaries and synced.index(temporaries[-1]) > len(synced) - 4  # the final file's temporary
    assert synced.count(str(tmp_path)) >= 2  # the folder, after each rename


def test_abandon_rewrites_the_stop_reason_in_place(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Setting stop_reason on the netCDF-3 partial file grew its header, and netCDF moved every record
    to make room (a kill meanwhile would have corrupted them).  It is reserved at a fixed length."""
    from heapflow.io import SnapshotFile
    from heapflow.io.netcdf import STOP_REASON_LENGTH

    killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    part = tmp_path / "run.nc.part"
    with netCDF4.Dataset(part) as nc:
        scene_toml, shape = nc.getncattr("scene"), nc["model_state"].shape[1:]
        assert len(nc.getncattr("stop_reason").encode()) == STOP_REASON_LENGTH
    before = part.read_bytes()
    reason = "interrupted (Ctrl-C or SIGTERM) at t = 1290 s; continue with --resume, " + "é" * 700  # cut to fit
    SnapshotFile.reopen(tmp_path / "run.nc", scene_toml, shape).abandon(reason)
    after = part.read_bytes()
    assert len(after) == len(before)
    changed = np.flatnonzero(np.frombuffer(before, np.uint8) != np.frombuffer(after, np.uint8))
    assert changed.size and changed[-1] - changed[0] < STOP_REASON_LENGTH  # the reason's bytes only: no record moved
    with open_output(part) as ds:
        assert ds.attrs["stop_reason"] == reason.encode()[:STOP_REASON_LENGTH].decode(errors="ignore").rstrip()
    shown = cli("show", "run.nc.part", cwd=tmp_path)
    assert shown.returncode == 0 and "  stopped    interrupted (Ctrl-C or SIGTERM) at t = 1290 s;" in shown.stdout
    assert not any(line.endswith(" ") for line in shown.stdout.splitlines())


def test_show_of_a_part_counts_only_its_committed_records(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A record whose time is written but whose commit is not (a kill between the two) was shown, and
    read by open_output, as a snapshot; --resume never counted it."""
    killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    part = tmp_path / "run.nc.part"
    with netCDF4.Dataset(part, "a") as nc:
        n = int(nc["committed_records"][...])
        nc["committed_records"].assignValue(n - 1)
    with open_output(part) as ds:
        assert ds.sizes["t"] == n - 1
    shown = cli("show", "run.nc.part", cwd=tmp_path)
    assert shown.returncode == 0 and f"  times      {n - 1} snapshots" in shown.stdout, shown.stdout
    with netCDF4.Dataset(part, "a") as nc:  # a damaged record (checksum mismatch) ends the intact ones too
        nc["height"][n - 5, 0] = 1.0
    with open_output(part) as ds:
        assert ds.sizes["t"] == n - 5


SMALL = ("run", "lead-beads", "-o", "r.nc", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50")


def test_a_symlinked_part_is_never_written_through(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--overwrite replaces a symbolic link at FILE.part; a plain run and --resume refuse it in one line;
    the file it points to is never touched, nor through a symbolic link in place of the lock file."""
    target = tmp_path / "v"
    target.write_text("data\n")
    part = tmp_path / "r.nc.part"
    part.symlink_to("v")
    cli(*SMALL, cwd=tmp_path).assert_refused("'r.nc.part' is a symbolic link, never written through")
    assert target.read_text() == "data\n" and part.is_symlink()
    cli(*SMALL, "--resume", cwd=tmp_path).assert_refused("--resume: 'r.nc.part' is a symbolic link")
    assert target.read_text() == "data\n" and part.is_symlink()
    done = cli(*SMALL, "--overwrite", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert target.read_text() == "data\n" and not part.exists() and not part.is_symlink()
    # an interrupted run's partial file behind the link: --resume would have appended to it through the link
    killed_at_finish(tmp_path, monkeypatch, KeyboardInterrupt())
    (tmp_path / "run.nc.part").rename(tmp_path / "elsewhere.part")
    (tmp_path / "run.nc.part").symlink_to("elsewhere.part")
    before = (tmp_path / "elsewhere.part").read_bytes()
    cli(*ARGS, "--resume", cwd=tmp_path).assert_refused("--resume: 'run.nc.part' is a symbolic link")
    assert (tmp_path / "elsewhere.part").read_bytes() == before and not (tmp_path / "run.nc").exists()
    lock = tmp_path / ".r2.nc.lock"
    lock.symlink_to("v")
    cli(*SMALL[:3], "r2.nc", *SMALL[4:], cwd=tmp_path).assert_refused("is a symbolic link, never written through")
    assert target.read_text() == "data\n" and lock.is_symlink() and not (tmp_path / "r2.nc").exists()

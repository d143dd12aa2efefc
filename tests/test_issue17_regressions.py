"""Regression tests for the cases of issue 17 that no other test file checks against the code before the issue's
work (commit eedb794): each fails there, but for test_overwrite_never_replaces_a_folder_or_a_device (the issue's
own reproductions, refused already at eedb794).  An output that cannot be written (no permission, a full
disk) is refused as a run's failed final write is: one line naming the file and the cause, exit status 2."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from helpers import wait_for_snapshots, with_attrs_of

from heapflow import load_scene, run

SWEEP = ("--set", "numerics.nx=20", "--vary", "source.drop_height=0.01,0.02", "--steady")
RUN = ("run", "lead-beads", "-o", "run.nc", "--quiet", "--set", "numerics.nx=20")


def _part_without_snapshots(steady_file: Path, folder: Path) -> Path:
    """What a run that has just started leaves: heapflow's attributes, no snapshot yet."""
    empty = xr.Dataset(
        {"height": (("t", "x"), np.zeros((0, 20)))}, coords={"t": np.zeros(0), "x": np.linspace(0, 0.2, 20)}
    )
    return with_attrs_of(steady_file, empty, folder / "r.nc.part", product="run")


def _heapflow(*args: str) -> list[str]:
    return [sys.executable, "-m", "heapflow", *args]


def _one_line_error(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heapflow"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], proc.stderr


# ---------------------------------------------------------------- item 10: show/fit/plot of odd files


@pytest.mark.parametrize("command", ["plot", "fit"])
def test_plot_and_fit_of_a_part_without_snapshots_is_one_line(
    cli, tmp_path: Path, steady_file: Path, command: str
) -> None:
    """`heapflow plot|fit FILE.part` of a run that has not written its first snapshot (IndexError)."""
    part = _part_without_snapshots(steady_file, tmp_path)
    cli(command, str(part), cwd=tmp_path).assert_refused("r.nc.part")
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize("contents", ["automaton without its counts", "text heights"])
def test_plot_of_other_contents_is_one_line(cli, tmp_path: Path, steady_file: Path, contents: str) -> None:
    """A file with heapflow's attributes and other contents: `heapflow plot` (KeyError: 'distance')."""
    if contents == "text heights":
        ds = xr.Dataset({"height": (("x",), np.array(["a", "b"], dtype=object))})
        extra: dict[str, str] = {}
    else:
        ds = xr.Dataset({"height": (("x",), np.zeros(3))})
        extra = {"stop_reason": "done", "engine": "automaton"}
    path = with_attrs_of(steady_file, ds, tmp_path / "odd.nc", **extra)
    cli("plot", str(path), "-o", str(tmp_path / "odd.png")).assert_refused("odd.nc")
    assert not (tmp_path / "odd.png").exists()


# ---------------------------------------------------------------- item 6: plot as the user typed it


def test_plot_to_a_link_never_writes_through_it(cli, tmp_path: Path, steady_file: Path) -> None:
    """`ln -s victim link.png; heapflow plot small.nc -o link.png` overwrote victim (the old plot had no
    --overwrite; test_output_safety.py's test of the link passes it, which the old code refused as unknown)."""
    victim = tmp_path / "victim"
    victim.write_bytes(b"keep me")
    (tmp_path / "link.png").symlink_to(victim)
    proc = cli("plot", str(steady_file), "-o", "link.png", cwd=tmp_path)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert victim.read_bytes() == b"keep me", "written through the link"


def test_plot_never_replaces_the_file_it_plots(cli, tmp_path: Path, steady_file: Path) -> None:
    """`cp run.nc data.png; heapflow plot data.png` replaced the input by its own figure."""
    data = tmp_path / "data.png"
    data.write_bytes(steady_file.read_bytes())
    proc = cli("plot", "data.png", cwd=tmp_path)
    proc.assert_refused("data.png")
    assert data.read_bytes() == steady_file.read_bytes()


# ---------------------------------------------------------------- item 10: unwritable folders, full disks


def _without_write_permission() -> list[str]:
    """A prefix that runs a command without the right to write into a folder of mode 0555: as root, without
    the capability that lets root write anywhere (CAP_DAC_OVERRIDE)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root, and no setpriv to drop CAP_DAC_OVERRIDE")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


@pytest.mark.parametrize("command", ["steady", "plot", pytest.param("sweep", marks=pytest.mark.slow)])
def test_an_unwritable_folder_is_one_line(tmp_path: Path, steady_file: Path, command: str) -> None:
    """`-o ro/OUT` into a folder the user may not write (PermissionError)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    args = {
        "steady": ("steady", "lead-beads", "-o", "ro/s.nc", "--set", "numerics.nx=20"),
        "plot": ("plot", str(steady_file), "-o", "ro/p.png"),
        "sweep": ("sweep", "lead-beads", "-o", "ro/k.nc", *SWEEP),
    }[command]
    prefix = _without_write_permission()
    folder.chmod(0o555)
    try:
        proc = subprocess.run([*prefix, *_heapflow(*args)], cwd=tmp_path, capture_output=True, text=True, timeout=240)
    finally:
        folder.chmod(0o755)
    assert proc.returncode == 2, proc.stderr
    _one_line_error(proc, "Permission denied", "ro")
    assert not list(folder.iterdir())


@pytest.mark.parametrize("command", ["steady", "plot", pytest.param("sweep", marks=pytest.mark.slow)])
def test_a_full_disk_is_one_line(tmp_path: Path, steady_file: Path, command: str) -> None:
    """ "Every full-disk case": the file size limit (ulimit -f 4, 4 KiB) reached by steady, plot and sweep
    (OSError: File too large, RuntimeError: NetCDF: HDF error, in tracebacks)."""
    args = {
        "steady": ("steady", "lead-beads", "-o", "s.nc", "--set", "numerics.nx=20"),
        "plot": ("plot", str(steady_file), "-o", "p.png"),
        "sweep": ("sweep", "lead-beads", "-o", "k.nc", *SWEEP),
    }[command]
    command_line = "ulimit -f 4; exec " + " ".join(f"'{a}'" for a in _heapflow(*args))
    proc = subprocess.run(["bash", "-c", command_line], cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2, proc.stderr
    _one_line_error(proc, "File too large")
    assert not any(p.suffix in (".nc", ".png") for p in tmp_path.iterdir())  # no file under the output's name
    assert not list(tmp_path.rglob("*.part")), "a temporary was left"  # nor a temporary beside it


def test_a_refused_write_is_one_output_error_and_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, steady_file: Path
) -> None:
    """The central conversion (``write_atomically``): the OS's error at any step of the write is an
    OutputWriteError (an OutputFileError and an OSError), one line naming the output and the cause, kept
    across a pickle (dask); the temporary is removed.  An error that is not a write's (a bug, a value netCDF
    cannot store) is not converted."""
    import errno
    import pickle

    from heapflow.io import netcdf

    def full(path: Path) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(netcdf, "fsync_file", full)
    with xr.open_dataset(steady_file) as ds:
        ds = ds.load()
    with pytest.raises(netcdf.OutputWriteError) as caught:
        netcdf.write_netcdf(ds, tmp_path / "s.nc")
    message = str(caught.value)
    assert message == f"output {str(tmp_path / 's.nc')!r}: cannot be written (No space left on device)"
    assert caught.value.cli_message() == message and caught.value.cause == "No space left on device"
    assert str(pickle.loads(pickle.dumps(caught.value))) == message
    assert isinstance(caught.value, netcdf.OutputFileError) and list(tmp_path.iterdir()) == []
    assert isinstance(caught.value, OSError) and caught.value.errno == errno.ENOSPC  # caught as a failed write was

    def bug(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise TypeError("not a write error")

    with pytest.raises(TypeError):
        netcdf.write_atomically(tmp_path / "t.nc", bug)
    assert list(tmp_path.iterdir()) == []


def test_a_refused_final_write_of_a_run_says_the_part_is_kept(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run whose final write the OS refuses (through the real write_netcdf) keeps its .part and says so, with
    how to continue: one line, exit 2, no temporary left."""
    import errno

    from heapflow.io import netcdf

    def full(path: Path) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(netcdf, "fsync_file", full)
    proc = cli(*RUN, "--set", "numerics.t_end=50", cwd=tmp_path)
    proc.assert_refused("'run.nc': cannot be written (No space left on device)")
    assert (tmp_path / "run.nc.part").is_file() and not (tmp_path / "run.nc").exists()
    assert not list(tmp_path.glob(".run.nc.*.part"))
    assert proc.stderr.strip() == (
        "heapflow: error: output 'run.nc': cannot be written (No space left on device); the snapshots are kept in "
        "'run.nc.part': make room and continue with --resume"
    )


# ---------------------------------------------------------------- item 7: two writers of one output


def test_a_second_run_to_a_running_output_is_refused_and_the_first_goes_on(cli, tmp_path: Path) -> None:
    """Two runs to the same -o: the second (with --overwrite) used to remove the first's partial file and write
    its own scene there; now the first holds a lock and the second is refused in one line."""
    never_steady = ("--set", "output.interval=1", "--set", "numerics.steady_tol=1e-14")
    first = subprocess.Popen(
        _heapflow("run", "lead-beads", "-o", "r.nc", "--quiet", "--set", "numerics.nx=40", *never_steady),
        cwd=tmp_path,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for_snapshots(tmp_path / "r.nc.part", 3, first)
        second = cli(
            "run", "lead-beads", "-o", "r.nc", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50",
            "--overwrite", cwd=tmp_path,
        )  # fmt: skip
        second.assert_refused("another heapflow process is writing it")
        assert first.poll() is None and not (tmp_path / "r.nc").exists()
        wait_for_snapshots(tmp_path / "r.nc.part", 6, first)  # the first run's file, still growing
    finally:
        first.kill()
        first.communicate(timeout=60)


# ---------------------------------------------------------------- item 4 and 10: -o a folder or a device


@pytest.mark.parametrize("command", ["steady", "run", "sweep", "device"])
def test_overwrite_never_replaces_a_folder_or_a_device(cli, tmp_path: Path, command: str) -> None:
    """`-o DIR --overwrite` (run, steady, sweep) and `mknod fakenull c 1 3; heapflow steady lead-beads -o fakenull
    --overwrite`: refused up front, the folder or device left as it was.  (Refused already at eedb794: fixed
    before the issue's work, by bbbcda9; kept as the issue's own reproductions.)"""
    target = tmp_path / "out.nc"
    if command == "device":
        try:
            os.mknod(target, 0o644 | stat.S_IFCHR, os.makedev(1, 3))
        except PermissionError:
            pytest.skip("no permission to make a device node")
        command = "steady"
    else:
        target.mkdir()
    args = {
        "steady": ("steady", "lead-beads", "--set", "numerics.nx=20"),
        "run": ("run", "lead-beads", "--quiet", "--set", "numerics.nx=20", "--set", "numerics.t_end=50"),
        "sweep": ("sweep", "lead-beads", *SWEEP),
    }[command]
    cli(*args, "-o", "out.nc", "--overwrite", cwd=tmp_path).assert_refused("not a regular file")
    mode = target.lstat().st_mode
    assert stat.S_ISDIR(mode) or stat.S_ISCHR(mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.nc"]


# ---------------------------------------------------------------- items 1-3: resuming a damaged partial file


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> xr.Dataset:
    return run(load_scene("lead-beads", {"numerics.nx": 20}), tmp_path_factory.mktemp("full") / "run.nc")


def interrupted_part(folder: Path, monkeypatch: pytest.MonkeyPatch, snapshots: int = 60) -> Path:
    """The partial file of a run stopped after ``snapshots`` snapshots (of 131), as a Ctrl-C leaves it: the
    interrupt is raised where the next snapshot would be written."""
    from heapflow.io import sink as sink_module

    real = sink_module.SnapshotFile.append
    calls = [0]

    def append(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] > snapshots:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(sink_module.SnapshotFile, "append", append)
        try:
            run(load_scene("lead-beads", {"numerics.nx": 20}), folder / "run.nc")
        except KeyboardInterrupt:
            pass
    part = folder / "run.nc.part"
    assert part.is_file() and not (folder / "run.nc").exists()
    return part


def resumed_like_the_uninterrupted_run(folder: Path, reference: xr.Dataset) -> None:
    """The finished file's steady shape is the uninterrupted run's (to 1e-6 of the relief: a resume restarts
    the integrator), its mass balanced; nothing else is left."""
    with xr.open_dataset(folder / "run.nc") as done:
        relief = float(reference["steady_shape"].max() - reference["steady_shape"].min())
        gap = float(np.abs(done["steady_shape"].values - reference["steady_shape"].values).max())
        assert gap <= 1e-6 * relief, gap / relief
        assert abs(float(done["mass_balance_error"])) < 1e-6
    assert not (folder / "run.nc.part").exists()


def test_a_record_with_its_time_but_not_its_fields_is_not_resumed_from(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    """Item 2: a full disk wrote a record's time but not its fields; complete_records counted it and --resume
    started from the zeros there, exit 0 with heights 1.68 m too high."""
    import netCDF4

    part = interrupted_part(tmp_path, monkeypatch)
    with netCDF4.Dataset(part, "a") as nc:
        k = int(nc["t"][:].size) - 10
        nc["model_state"][k:, ...] = 0.0
        nc["height"][k:, :] = 0.0
    resumed = cli(*RUN, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    resumed_like_the_uninterrupted_run(tmp_path, uninterrupted)


def test_a_truncated_part_of_an_interrupted_run_is_not_resumed_from_zeros(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset
) -> None:
    """Item 3: `head -c N src.nc.part > r.nc.part; heapflow run ... --resume` restarted from an all-zero state,
    exit 0, with a mass balance error of 3-29 %."""
    part = interrupted_part(tmp_path, monkeypatch)
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    resumed = cli(*RUN, "--resume", cwd=tmp_path)
    if resumed.returncode == 0:  # resumed from the last intact record
        resumed_like_the_uninterrupted_run(tmp_path, uninterrupted)
    else:  # or refused, in one line
        resumed.assert_refused("run.nc")


@pytest.mark.parametrize("derived", [False, True], ids=["plain", "with derived variables"])
def test_a_part_left_beside_the_finished_file_is_not_resumed(
    cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uninterrupted: xr.Dataset, derived: bool
) -> None:
    """Item 1: a kill between the rename of the finished file and the removal of the .part leaves both; --resume
    gave a traceback (the old finish had added the derived variables to the .part: "String match to name in
    use"), or, without them, resumed the leftover and replaced the finished file.  Now the leftover is
    recognised and removed, in one line, and the finished file is left as it was."""
    import netCDF4

    part = interrupted_part(tmp_path, monkeypatch)
    saved = tmp_path / "saved"
    saved.write_bytes(part.read_bytes())
    assert cli(*RUN, "--resume", cwd=tmp_path).returncode == 0
    finished = (tmp_path / "run.nc").read_bytes()
    part.write_bytes(saved.read_bytes())  # both FILE and FILE.part
    if derived:
        with netCDF4.Dataset(part, "a") as nc:
            nc.createVariable("mass_balance_error", "f8", ())[...] = 0.0
            nc.createVariable("steady_shape", "f8", ("x",))[:] = 0.0
    proc = cli(*RUN, "--resume", cwd=tmp_path)
    assert proc.returncode in (0, 2) and "Traceback" not in proc.stderr, proc.stderr
    assert (tmp_path / "run.nc").read_bytes() == finished, "the finished file was replaced"
    assert not part.exists() and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    resumed_like_the_uninterrupted_run(tmp_path, uninterrupted)

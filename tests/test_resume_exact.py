"""A resumed run goes on from the solver checkpoint kept beside the partial file, bit for bit.

Each run is stopped as Ctrl-C stops it (a KeyboardInterrupt raised right after its k-th record is
committed, where the signal would be raised), so its last checkpoint is the one `abandon()` writes,
at that record; `--resume` then recomputes nothing and must give the uninterrupted run's numbers
exactly: the BDF2 loop's steps do not depend on where it is interrupted, and the checkpoint holds its
whole state.  Exactness, not a tolerance: any lost piece of state (a step size, the multistep history,
the Jacobian kept across steps, the outflow integral, the funnel's height) shows as a difference.
The SIGKILL harness (tests/test_kill_harness.py, tox -e slow) checks the same through real kills.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from heapflow import load_scene, run
from heapflow.io import sink as sink_module
from heapflow.io.sink import SnapshotFile, checkpoint_path

#: Scenes whose processes and trackers each carry state across a snapshot: the default centre pour,
#: a fixed funnel (its height follows the heap at the snapshots), a side pour into an open edge (the
#: outflow integrated in the loop).
SCENES = {
    "centre": ("lead-beads", {"numerics.nx": 40}),
    "fixed-funnel": ("glass-beads", {"numerics.nx": 40, "source.funnel": "fixed", "numerics.t_end": 300.0}),
    "side-open": (
        "lead-beads",
        {"numerics.nx": 40, "cell.boundary": "open", "source.position": "side", "numerics.t_end": 300.0},
    ),
}


def interrupted_after(monkeypatch: pytest.MonkeyPatch, records: int) -> None:
    """Make the next run raise KeyboardInterrupt once its ``records``-th record is committed."""
    real = SnapshotFile.append

    def append(self: SnapshotFile, *args, **kwargs) -> None:
        real(self, *args, **kwargs)
        if self.count == records:
            raise KeyboardInterrupt

    monkeypatch.setattr(SnapshotFile, "append", append)


@pytest.mark.parametrize("case", list(SCENES))
@pytest.mark.parametrize("stop", [1, 9])
def test_a_resumed_run_is_the_uninterrupted_run_bit_for_bit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, case: str, stop: int
) -> None:
    name, overrides = SCENES[case]
    scene = load_scene(name, overrides)
    reference = run(scene, tmp_path / "ref.nc")
    monkeypatch.setattr(sink_module, "CHECKPOINT_SECONDS", 1e9)  # only the first and abandon()'s are written
    with monkeypatch.context() as patch:
        interrupted_after(patch, stop)
        cut = run(scene, tmp_path / "r.nc")
    assert cut.attrs["stop_reason"].startswith("interrupted") and cut.sizes["t"] == stop
    assert checkpoint_path(tmp_path / "r.nc").is_file()
    done = run(scene, tmp_path / "r.nc", resume=True)
    assert done.attrs["resumed_at"] == f"{float(reference['t'][stop - 1]):g} s"
    for var in reference.data_vars:
        np.testing.assert_array_equal(done[var].values, reference[var].values, err_msg=var)
    np.testing.assert_array_equal(done["t"].values, reference["t"].values)
    assert done.attrs["rhs_evaluations"] == reference.attrs["rhs_evaluations"]  # the same steps, not only results
    assert not checkpoint_path(tmp_path / "r.nc").exists()


def test_a_checkpoint_of_another_record_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A checkpoint whose record's checksum is not the file's (here: another run's file put beside) is
    ignored: the run goes on afresh from the last record, the same solution to the tolerances."""
    scene = load_scene("lead-beads", {"numerics.nx": 40})
    other = load_scene("lead-beads", {"numerics.nx": 40, "material.restitution": 0.55})
    monkeypatch.setattr(sink_module, "CHECKPOINT_SECONDS", 1e9)
    for which, path in ((other, tmp_path / "o.nc"), (scene, tmp_path / "r.nc")):
        with monkeypatch.context() as patch:
            interrupted_after(patch, 9)
            run(which, path)
    checkpoint_path(tmp_path / "o.nc").replace(checkpoint_path(tmp_path / "r.nc"))
    done = run(scene, tmp_path / "r.nc", resume=True)
    reference = run(scene)
    assert done.attrs["resumed_at"] == f"{float(reference['t'][8]):g} s"  # from the last record, afresh
    scale = float(np.abs(reference["height"]).max())
    common = np.intersect1d(done["t"].values, reference["t"].values)
    gap = float(np.abs(done["height"].sel(t=common) - reference["height"].sel(t=common)).max())
    # afresh: other steps, the same solution to the tolerances (rtol 1e-6: the kill test measured 1e-8)
    assert 0.0 < gap < 1e-5 * scale


def test_a_checkpoint_is_used_only_when_its_record_index_time_and_checksum_all_match(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The checkpoint names the record it was taken at by its index, time and checksum; each alone not
    matching the partial file's record makes it another run's (or a stale one) and it is not used.
    The checkpoint is rewritten by hand with one of the three changed: time the same and checksum
    off by one ulp, checksum the same and time later, index beyond the intact records."""
    import netCDF4

    from heapflow.io.netcdf import intact_records
    from heapflow.io.sink import _read_checkpoint

    scene = load_scene("lead-beads", {"numerics.nx": 40})
    monkeypatch.setattr(sink_module, "CHECKPOINT_SECONDS", 1e9)
    with monkeypatch.context() as patch:
        interrupted_after(patch, 3)
        run(scene, tmp_path / "r.nc")
    where = checkpoint_path(tmp_path / "r.nc")
    with np.load(where) as stored:
        original = {name: np.array(stored[name]) for name in stored.files}
    part = tmp_path / "r.nc.part"
    with netCDF4.Dataset(part) as nc:
        nc.set_auto_mask(False)
        good, _ = intact_records(nc)
        found = _read_checkpoint(tmp_path / "r.nc", nc, good)
        assert found is not None and found[0] == int(original["record"]) + 1 == good
        changes = {
            "record_checksum": np.nextafter(original["record_checksum"], np.inf),
            "t": original["t"] * (1 + 1e-12),
            "record": np.array(good),
        }
        for name, value in changes.items():
            np.savez(where.with_suffix(".npz"), **{**original, name: value})
            where.with_suffix(".npz").replace(where)
            assert _read_checkpoint(tmp_path / "r.nc", nc, good) is None, name
        np.savez(where.with_suffix(".npz"), **original)  # and the original again: used
        where.with_suffix(".npz").replace(where)
        assert _read_checkpoint(tmp_path / "r.nc", nc, good) is not None

"""Steady sweeps (``sweep(..., steady=True)``, ``heapflow sweep --steady``): every member's translating state
solved directly, in chunks along the last varied key, each member started from its neighbour's state."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from heapflow import OutputFileError, SceneError, load_scene, run, translating_state
from heapflow.io.variables import VARIABLES
from heapflow.sweep import STATUS, STEADY_RESULTS, SweepError, plan, store_path, sweep
from heapflow.sweep.plan import chains

#: 40 cells: a member's translating state in a few ms, its stability in a few more.
SCENE = {"numerics.nx": 40}
Z0 = [0.01, 0.03, 0.05, 0.07, 0.09, 0.11]
#: The time-stepped runs the translating states are checked against: steady to round-off.
TIGHT = {"numerics.steady_tol": 1e-12, "numerics.rtol": 1e-9, "numerics.atol": 1e-12}
NOWHERE = "tcp://127.0.0.1:9"  # nothing listens: a sweep that connected would fail


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """One two-worker LocalCluster for the module's sweeps (reached by address, as a remote one would be)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as local:
        yield local.scheduler_address


@pytest.fixture(scope="module")
def z0_sweep(cluster: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six drop heights on two workers, the member store kept (as an interrupted sweep would leave it)."""
    path = tmp_path_factory.mktemp("steady") / "z0.nc"
    scene = load_scene("lead-beads", SCENE)
    with pytest.MonkeyPatch.context() as patch:  # the module, not the function heapflow.sweep.sweep
        patch.setattr(sys.modules["heapflow.sweep.sweep"], "remove_store", lambda store: None)
        sweep(scene, {"source.drop_height": Z0}, path, scheduler=cluster, progress=False, steady=True)
    return path


def relief(shape: xr.DataArray) -> float:
    return float(shape.max() - shape.min())


# --------------------------------------------------------------------------
# chunks and checks, before any cluster
# --------------------------------------------------------------------------


def test_chunks_follow_the_last_key_and_keep_a_few_members_each() -> None:
    _, members = plan(load_scene("lead-beads", SCENE), {"material.gamma": [0.1, 0.2], "source.drop_height": Z0[:5]})
    chunks = chains(members, 8)
    assert [[m.flat for m in c] for c in chunks] == [[0, 1, 2], [3, 4], [5, 6, 7], [8, 9]]
    assert all(len({m.index[0] for m in c}) == 1 for c in chunks)  # one gamma a chunk: along drop_height
    resumed = [m for m in members if m.flat not in (1, 6)]  # members done are skipped, the chains close up
    assert [[m.flat for m in c] for c in chains(resumed, 2)] == [[0, 2, 3, 4], [5, 7, 8, 9]]
    assert [len(c) for c in chains(members, 1)] == [5, 5]  # a chunk per chain at least


def test_a_scene_without_a_translating_state_is_refused_before_any_cluster(tmp_path: Path) -> None:
    scene = load_scene("lead-beads", SCENE)
    with pytest.raises(SceneError, match='engine: got "automaton"'):
        sweep(scene, {"engine": ["pde", "automaton"]}, tmp_path / "s.nc", scheduler=NOWHERE, steady=True)
    with pytest.raises(SceneError, match=r'source\.funnel: got "fixed"'):
        sweep(scene, {"source.funnel": ["tracking", "fixed"]}, tmp_path / "s.nc", scheduler=NOWHERE, steady=True)
    with pytest.raises(SweepError, match=r"a steady sweep .* has no run files"):
        sweep(scene, {"source.drop_height": Z0}, tmp_path / "s.nc", scheduler=NOWHERE, steady=True, snapshots=True)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------
# the members, against single solves and time-stepped runs
# --------------------------------------------------------------------------


def test_members_equal_single_translating_states(z0_sweep: Path) -> None:
    """A neighbour's state is only a fallback start: each member is its scene's translating state
    (measured: to 5e-16 of the relief), rising at W / width."""
    with xr.open_dataset(z0_sweep) as ds:
        assert (ds["status"] == STATUS["done"]).all() and (ds["message"] == "").all()
        assert ds.attrs["sweep_model"] == "translating state" and ds.attrs["members_done"] == "6"
        # the march is these members' fixed point itself: no neighbour's state was needed
        assert not any("previous member's state" in str(s) for s in ds["stop_reason"].values)
        for z0 in Z0:
            scene = load_scene("lead-beads", {**SCENE, "source.drop_height": z0})
            single = translating_state(scene)
            member = ds.sel(source_drop_height=z0)
            shape = single["steady_shape"]
            np.testing.assert_allclose(member["steady_shape"], shape, rtol=0, atol=1e-10 * relief(shape))
            np.testing.assert_array_equal(ds["x"], single["x"])
            speed = scene.source.flux / scene.cell.width
            np.testing.assert_allclose(float(member["translation_speed"]), speed, rtol=1e-12)
            assert float(member["fixed_point_residual"]) < 1e-9 and float(member["fixed_point_iterations"]) >= 1
            # the co-moving Jacobian is far from normal: the shapes' 1e-13 moves its eigenvalues by ~1e-6
            lead = float(single["eigenvalue_real"][0])
            np.testing.assert_allclose(float(member["leading_eigenvalue_real"]), lead, rtol=1e-4)
            assert str(member["stop_reason"].item()).startswith("stable: every mode decays")
            for name in ("steady_time", "mass_balance_error", "translation_residual", "deviation_from_analytic"):
                assert np.isnan(float(member[name])), name  # a run's results: none


@pytest.mark.parametrize("z0", [Z0[0], Z0[-1]])
def test_members_equal_time_stepped_runs(z0_sweep: Path, z0: float) -> None:
    """The run's steady shape at tight tolerances (measured by the lead: 1e-13 to 1e-15 of the relief)."""
    ran = run(load_scene("lead-beads", {**SCENE, **TIGHT, "source.drop_height": z0}), progress=False)
    assert ran.attrs["stop_reason"].startswith("steady")
    with xr.open_dataset(z0_sweep) as ds:
        member = ds.sel(source_drop_height=z0)
        shape = member["steady_shape"]
        np.testing.assert_allclose(shape, ran["steady_shape"], rtol=0, atol=1e-8 * relief(shape))
        np.testing.assert_allclose(float(member["translation_speed"]), float(ran["translation_speed"]), rtol=1e-6)


def test_steady_sweep_file_schema(z0_sweep: Path) -> None:
    with xr.open_dataset(z0_sweep) as ds:
        for var in ds.variables:
            if var != "source_drop_height":
                assert var in VARIABLES and ds[var].attrs["long_name"] == VARIABLES[str(var)].long_name
        assert set(STEADY_RESULTS) <= set(ds.data_vars)
        assert ds["leading_eigenvalue_real"].attrs["units"] == "s-1"
        assert "steady=True" in ds.attrs["history"]


# --------------------------------------------------------------------------
# the store: a rerun skips what is done; steady and run sweeps are kept apart
# --------------------------------------------------------------------------


def test_a_rerun_solves_only_the_members_not_stored(z0_sweep: Path, cluster: str) -> None:
    scene, vary = load_scene("lead-beads", SCENE), {"source.drop_height": Z0}
    store = store_path(z0_sweep)
    files = sorted(store.glob("member-*.nc"))
    assert len(files) == 6
    with xr.open_dataset(z0_sweep) as first:
        first = first.load()
    # as if interrupted after the first chunk: no combined file, the second chunk's members not stored
    z0_sweep.unlink()
    for file in files[3:]:
        file.unlink()
    stamps = [f.stat().st_mtime_ns for f in files[:3]]
    # a run sweep of the same scene and values is another sweep: refused, nothing started
    with pytest.raises(OutputFileError, match="holds the members of another sweep"):
        sweep(scene, vary, z0_sweep, scheduler=NOWHERE, progress=False)
    time.sleep(0.01)
    with pytest.MonkeyPatch.context() as patch:  # the store kept once more, to look at it
        patch.setattr(sys.modules["heapflow.sweep.sweep"], "remove_store", lambda store: None)
        again = sweep(scene, vary, z0_sweep, scheduler=cluster, progress=False, steady=True)
    assert [f.stat().st_mtime_ns for f in files[:3]] == stamps  # read back, not solved again
    assert all(f.is_file() for f in files[3:])  # solved and stored again
    np.testing.assert_array_equal(again["member_wall_time"][:3], first["member_wall_time"][:3])
    assert (again["member_wall_time"][3:] != first["member_wall_time"][3:]).all()
    xr.testing.assert_equal(again.drop_vars("member_wall_time"), first.drop_vars("member_wall_time"))
    # every member stored: a rerun combines them without a cluster and removes the store; once finished, the
    # steady rerun returns the file as it is, and a run sweep is refused
    done = sweep(scene, vary, z0_sweep, scheduler=NOWHERE, progress=False, steady=True)
    assert done.attrs["members_done"] == "6" and not store.exists()
    before = z0_sweep.stat().st_mtime_ns
    xr.testing.assert_identical(sweep(scene, vary, z0_sweep, scheduler=NOWHERE, progress=False, steady=True), done)
    assert z0_sweep.stat().st_mtime_ns == before
    with pytest.raises(OutputFileError, match="holds another sweep"):
        sweep(scene, vary, z0_sweep, scheduler=NOWHERE, progress=False)


def test_an_unstable_member_is_done_and_says_so(cluster: str) -> None:
    """material.gamma = 1 gives lead beads a Hopf-unstable translating state: solved, stored, flagged."""
    ds = sweep(
        load_scene("lead-beads", SCENE), {"material.gamma": [0.5, 1.0]}, scheduler=cluster, progress=False, steady=True
    )
    assert (ds["status"] == STATUS["done"]).all()
    stable, unstable = ds.sel(material_gamma=0.5), ds.sel(material_gamma=1.0)
    assert stable["message"].item() == "" and str(stable["stop_reason"].item()).startswith("stable: ")
    message = str(unstable["message"].item())
    assert message.startswith("unstable: Re lambda = ") and "Hopf pair" in message
    assert str(unstable["stop_reason"].item()).startswith(message)
    assert float(unstable["leading_eigenvalue_real"]) > 0 and abs(float(unstable["leading_eigenvalue_imag"])) > 0
    assert float(stable["leading_eigenvalue_real"]) < 0


# --------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------


@pytest.mark.slow  # 4 s; the run sweep's two-worker CLI test stays in the fast run (test_sweep.py)
def test_cli_steady_sweep_on_two_local_workers(cli, tmp_path: Path) -> None:
    proc = cli(
        "sweep", "lead-beads", "--vary", "source.drop_height=0.01:0.1:4", "--steady", "--workers", "2",
        "-o", "s.nc", "--quiet", "--set", "numerics.nx=40", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    with xr.open_dataset(tmp_path / "s.nc") as ds:
        np.testing.assert_allclose(ds["source_drop_height"], [0.01, 0.04, 0.07, 0.1], rtol=1e-15)
        assert (ds["status"] == STATUS["done"]).all() and ds.attrs["sweep_model"] == "translating state"
        np.testing.assert_allclose(ds["translation_speed"], 1e-5 / 0.2, rtol=1e-12)
        assert ds.sizes["x"] == 40 and np.isfinite(ds["steady_shape"]).all()
        assert "heapflow sweep lead-beads --vary source.drop_height=0.01:0.1:4 --steady" in ds.attrs["history"]
    assert not (tmp_path / "s.nc.members").exists()

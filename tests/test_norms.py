"""The error norms of the adaptive steppers (heapflow.numerics.norms) and ``numerics.error_norm``.

The compiled norms against their formulas written out in numpy; what the volume norm changes (one
cell's error counts by 1/n, not 1/sqrt(n); an error spread evenly counts the same); Newton's
correction norm; and a run in each norm, which must reach the same steady shape (a translating
profile is an exact solution of BDF2, whatever its steps).
"""

from __future__ import annotations

import numpy as np
import pytest

from heapflow import load_scene, run
from heapflow.numerics import bdf2, norms
from heapflow.scene import SceneError

RTOL, ATOL = 1e-6, 1e-9


def _scale(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return ATOL + RTOL * np.maximum(np.abs(y), np.abs(z))


@pytest.fixture()
def sample() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, 0.05, 300)
    z = y + rng.normal(0.0, 1e-6, 300)
    v = rng.normal(0.0, 1e-8, 300)
    return v, y, z


def test_the_norms_are_their_formulas(sample: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """Each compiled norm equals its formula to round-off (a sum of 300 terms: relative 1e-13 is 500 eps)."""
    v, y, z = sample
    r = v / _scale(y, z)
    assert norms.scaled_rms(v, y, z, RTOL, ATOL) == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-13)
    assert norms.scaled_volume(v, y, z, RTOL, ATOL) == pytest.approx(np.mean(np.abs(r)), rel=1e-13)
    assert norms.scaled_max(v, y, z, RTOL, ATOL) == pytest.approx(np.max(np.abs(r)), rel=1e-13)
    share = 3.0
    beside = np.abs(v) / np.maximum(_scale(y, z), share * np.abs(z - y))
    assert norms.scaled_max_beside(v, y, z, z, y, share, RTOL, ATOL) == pytest.approx(np.max(beside), rel=1e-13)
    assert np.max(beside) < np.max(np.abs(r))  # the allowance widened some cells
    assert norms.scaled_max_beside(v, y, z, z, y, 0.0, RTOL, ATOL) == norms.scaled_max(v, y, z, RTOL, ATOL)
    for name, code in norms.NORMS.items():
        direct = norms.scaled_volume if name == "volume" else norms.scaled_rms
        assert norms.scaled_norm(v, y, z, RTOL, ATOL, code) == direct(v, y, z, RTOL, ATOL)


def test_the_volume_norm_counts_one_cell_by_its_share(sample: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """An error of one tolerance unit in one of n cells: 1/n in volume, 1/sqrt(n) in RMS; the same unit in
    every cell: 1 in both; and volume <= RMS always (Cauchy-Schwarz)."""
    _, y, z = sample
    n = y.size
    one = np.zeros(n)
    one[17] = _scale(y, z)[17]
    assert norms.scaled_volume(one, y, z, RTOL, ATOL) == pytest.approx(1.0 / n, rel=1e-14)
    assert norms.scaled_rms(one, y, z, RTOL, ATOL) == pytest.approx(1.0 / np.sqrt(n), rel=1e-14)
    even = _scale(y, z) * np.where(np.arange(n) % 2, 1.0, -1.0)
    assert norms.scaled_volume(even, y, z, RTOL, ATOL) == pytest.approx(1.0, rel=1e-14)
    assert norms.scaled_rms(even, y, z, RTOL, ATOL) == pytest.approx(1.0, rel=1e-14)
    v = sample[0]
    assert norms.scaled_volume(v, y, z, RTOL, ATOL) <= norms.scaled_rms(v, y, z, RTOL, ATOL)


def test_newtons_correction_norm_bounds_every_cell_in_the_volume_norm(
    sample: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """Volume: max(volume, NEWTON_TOL max_i |d_i| / w_i), so a correction passes NEWTON_TOL only when its
    volume is below NEWTON_TOL and no cell is above its allowance ``w_i``: one tolerance unit where the
    step's local error is small (``zp = z``, or the first step's ``lte_factor = 0``).  One cell at 2 units of
    300 has volume 0.0067, below NEWTON_TOL = 0.03, and still fails; RMS: the RMS norm itself."""
    v, y, z = sample
    one = np.zeros(y.size)
    one[5] = 2.0 * _scale(y, z)[5]
    assert norms.scaled_volume(one, y, z, RTOL, ATOL) < bdf2.NEWTON_TOL
    for zp, factor in ((z, 0.5), (y, 0.0)):
        assert bdf2.correction_norm(one, y, z, zp, factor, RTOL, ATOL, norms.VOLUME) == pytest.approx(
            2.0 * bdf2.NEWTON_TOL, rel=1e-14
        )
    assert bdf2.correction_norm(v, y, z, y, 0.5, RTOL, ATOL, norms.RMS) == norms.scaled_rms(v, y, z, RTOL, ATOL)


def test_newtons_allowance_in_a_cell_is_a_share_of_its_local_error(
    sample: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """Where a cell's local error ``C (z - zp)`` is many tolerances (the tip of the thin layer: up to ``n``
    tolerances in the volume norm), Newton's leftover there may be ``LEFTOVER_SHARE`` of it: a correction of
    ``LEFTOVER_SHARE`` times that error, in that cell alone, is exactly at the bound ``NEWTON_TOL``; twice it
    is twice the bound, and a cell whose error is within a tolerance keeps the bound of one unit."""
    _, y, z = sample
    sc = _scale(y, z)
    c = 2.0 / 9.0  # C at constant steps
    zp = z.copy()
    zp[5] = z[5] - 50.0 * sc[5] / c  # the cell's local error: 50 tolerances
    factor = bdf2.LEFTOVER_SHARE * c
    one = np.zeros(y.size)
    one[5] = bdf2.LEFTOVER_SHARE * 50.0 * sc[5]
    assert norms.scaled_max(one, y, z, RTOL, ATOL) == pytest.approx(5.0, rel=1e-12)
    assert norms.scaled_volume(one, y, z, RTOL, ATOL) < bdf2.NEWTON_TOL
    assert bdf2.correction_norm(one, y, z, zp, factor, RTOL, ATOL, norms.VOLUME) == pytest.approx(
        bdf2.NEWTON_TOL, rel=1e-12
    )
    assert bdf2.correction_norm(2.0 * one, y, z, zp, factor, RTOL, ATOL, norms.VOLUME) == pytest.approx(
        2.0 * bdf2.NEWTON_TOL, rel=1e-12
    )
    other = np.zeros(y.size)
    other[6] = 2.0 * sc[6]
    assert bdf2.correction_norm(other, y, z, zp, factor, RTOL, ATOL, norms.VOLUME) == pytest.approx(
        2.0 * bdf2.NEWTON_TOL, rel=1e-14
    )


def test_both_norms_reach_the_same_steady_shape() -> None:
    """The steady shape carries no time error (a rigidly translating profile is exact for BDF2), so the
    two norms' runs, with their different steps, agree to the steady test's tolerance: the profile is
    steady when dh/dt is uniform to steady_tol = 1e-6 of W/width, and the shape is known to that times the
    relief (measured 7.1e-10 of it at nx 50); bound 1e-6 of the relief.  And the volume norm is the
    cheaper: the thin layer's tip, one cell at a time, weighs 1/n in it instead of 1/sqrt(n), so its
    fillings are not resolved cell by cell (measured 8 258 against 10 581 rate evaluations; 13 139 against
    30 307 at nx 200)."""
    base = {"numerics.nx": 50, "numerics.solver": "bdf2"}
    volume = run(load_scene("lead-beads", {**base, "numerics.error_norm": "volume"}), progress=False)
    rms = run(load_scene("lead-beads", {**base, "numerics.error_norm": "rms"}), progress=False)
    assert str(volume.attrs["stop_reason"]).startswith("steady") and str(rms.attrs["stop_reason"]).startswith("steady")
    shape_v, shape_r = volume["steady_shape"].values, rms["steady_shape"].values
    relief = float(np.ptp(shape_r))
    assert float(np.max(np.abs(shape_v - shape_r))) < 1e-6 * relief
    assert int(volume.attrs["rhs_evaluations"]) < int(rms.attrs["rhs_evaluations"])


def test_a_bad_error_norm_is_refused_naming_the_key() -> None:
    with pytest.raises(SceneError, match=r'numerics\.error_norm: got .l2.; allowed: one of "volume", "rms"'):
        load_scene("lead-beads", {"numerics.error_norm": "l2"})


def test_quasi_static_step_doubling_difference_is_in_the_chosen_norm(
    sample: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """quasi-static's step-doubling error, the difference of one step and two half steps, is measured in
    numerics.error_norm with the tolerance of ``max(|h_n|, |h_{n+1}|)`` (``_difference(big, full, h)``):
    against the formulas written out, to round-off."""
    from heapflow.numerics import critical_state

    v, y, z = sample
    a = z + v
    r = (a - z) / _scale(y, z)
    scratch = np.empty_like(a)
    volume = critical_state._difference(a, z, y, RTOL, ATOL, norms.VOLUME, scratch)
    rms = critical_state._difference(a, z, y, RTOL, ATOL, norms.RMS, scratch)
    assert volume == pytest.approx(np.mean(np.abs(r)), rel=1e-12)
    assert rms == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-12)
    assert volume < rms  # a non-uniform difference: Cauchy-Schwarz strictly

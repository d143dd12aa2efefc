"""heapflow.analysis's mass balance, shape deviation and translation fit on synthetic series whose answers are
known by construction (issue 19): every expected value here is written from the construction, not from heapflow.

Round-off: the series are O(1e-2) m over O(1e2) s, built and reduced in float64 with sums of at most 41
terms; every exact answer is then recovered to a few eps of its scale (eps = 2.2e-16), and each tolerance
below is its estimate (or the measured error) times 2-5, with the measurement beside it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from heapflow.analysis import comoving_shape, fit_translation, mass_balance_error, shape_deviation

EPS = np.finfo(float).eps
X = np.linspace(0.0, 0.1, 41)
#: uneven snapshot times with t_0 > 0: a fit that assumed even spacing or t_0 = 0 would show it
T = np.array([10.0, 20.0, 35.0, 50.0, 80.0, 90.0, 130.0])
C = 5e-5  # m/s, the lead-beads scene's W / width
#: a profile with a crater, a slope and a ripple: relief 7.8e-3 m, mean 1.5e-2 m
H = 0.02 - 0.1 * X - 0.003 * np.exp(-X / 0.01) + 0.001 * np.cos(60 * X)


def series(profile: np.ndarray, times: np.ndarray = T, speed: float = C) -> xr.DataArray:
    h = profile[None, :] + speed * times[:, None]
    return xr.DataArray(h, dims=("t", "x"), coords={"t": times, "x": X})


def relief(a: np.ndarray) -> float:
    return float(a.max() - a.min())


# --------------------------------------------------------------------------
# fit_translation
# --------------------------------------------------------------------------


def test_an_exact_rigid_translation_is_fitted_exactly() -> None:
    """h = H(x) + c t: speed c, shape H - mean(H), residual 0, all to round-off.

    Estimate: the speed is a ratio of sums over 7 snapshots of mean heights near 2e-2 m that rise by
    c T = 6e-3 m, so a few eps x 2e-2 / 6e-3 ~ 5e-16 relative; the shape and the misfit a few eps of the
    2e-2 m heights, 4e-18 m and 5e-16 of the 7.8e-3 m relief.  Measured 4.4e-16, 6.9e-18 m and 8.9e-16;
    bounds 2e-15, 3e-17 m and 3e-15.
    """
    fit = fit_translation(series(H))
    assert fit.speed == pytest.approx(C, rel=2e-15, abs=0)
    np.testing.assert_allclose(fit.shape.values, H - H.mean(), rtol=0, atol=3e-17)
    assert 0 <= fit.residual < 3e-15
    assert (fit.t_start, fit.t_end, fit.snapshots) == (10.0, 130.0, 7)


def test_the_fit_window_starts_at_t_from() -> None:
    """Before t = 50 s the heap is not yet rigid (a bump that grows); from t_from = 50 s on it is: the fit over
    the window finds c and H exactly, as if the early snapshots were not there; over the whole series it
    cannot (the bump's growth is absorbed into the speed and the misfit)."""
    h = series(H).values.copy()
    bump = np.exp(-(((X - 0.05) / 0.01) ** 2)) * 1e-3
    early = T < 50.0
    h[early] += bump * (50.0 - T[early, None]) / 40.0
    height = xr.DataArray(h, dims=("t", "x"), coords={"t": T, "x": X})
    fit = fit_translation(height, t_from=50.0)
    assert fit.snapshots == 4 and fit.t_start == 50.0
    # round-off as in the exact rigid case: measured 6.7e-16 and 3.5e-18 m
    assert fit.speed == pytest.approx(C, rel=2e-15, abs=0)
    np.testing.assert_allclose(fit.shape.values, H - H.mean(), rtol=0, atol=3e-17)
    whole = fit_translation(height)
    assert whole.residual > 0.02  # the bump (1e-3 m, 13 % of the relief) shows in the misfit: measured 0.081


def test_a_fit_over_exactly_two_snapshots() -> None:
    """Two snapshots h0, h1 of any shapes: the speed is the rise of the mean, (<h1> - <h0>) / (t1 - t0); the
    base is their average less c tbar, so the shape is (h0 + h1)/2 minus its mean, and each snapshot misses
    the fit by +-(d - <d>)/2 with d = h1 - h0.  Round-off: a few eps (measured 0 on the speed and the shape,
    the same arithmetic; 2.2e-15 relative on the residual, a difference of two 1e-2 m heights over 7.8e-3 m);
    bounds 1e-15 (4.5 eps), 1e-17 m and 1e-14."""
    h0 = H
    h1 = 0.9 * H + 3e-4 * np.sin(80 * X) + 2e-3  # another shape, higher: not a rigid translation
    t0, t1 = 100.0, 140.0
    height = xr.DataArray(np.stack((h0, h1)), dims=("t", "x"), coords={"t": [t0, t1], "x": X})
    fit = fit_translation(height)
    speed = (h1.mean() - h0.mean()) / (t1 - t0)
    mid = 0.5 * (h0 + h1)
    d = h1 - h0
    assert fit.speed == pytest.approx(speed, rel=1e-15, abs=0)
    np.testing.assert_allclose(fit.shape.values, mid - mid.mean(), rtol=0, atol=1e-17)
    assert fit.residual == pytest.approx(np.abs(d - d.mean()).max() / 2 / relief(mid), rel=1e-14)
    assert fit.snapshots == 2


def test_a_fit_needs_two_snapshots() -> None:
    with pytest.raises(ValueError, match="at least two snapshots"):
        fit_translation(series(H), t_from=125.0)


def test_a_flat_translating_shape_has_an_absolute_residual() -> None:
    """A flat heap rising at c: relief 0, so the residual is the absolute misfit (m), not a division by zero.
    Exact input leaves a misfit of the round-off of c t ~ 6.5e-3 m (measured 1.7e-18 m, 1.2 eps of it);
    bound 5 eps of it.  The shape: measured exactly 0."""
    fit = fit_translation(series(np.full(X.size, 0.01)))
    assert fit.speed == pytest.approx(C, rel=2e-15, abs=0)
    assert np.abs(fit.shape.values).max() <= 5 * EPS * 0.01
    assert math.isfinite(fit.residual) and fit.residual <= 5 * EPS * C * T[-1]


# --------------------------------------------------------------------------
# shape_deviation
# --------------------------------------------------------------------------


def as_shape(a: np.ndarray) -> xr.DataArray:
    return xr.DataArray(a, dims="x", coords={"x": X})


def test_a_shape_offset_by_a_constant_does_not_deviate() -> None:
    """Both means are removed: an offset of 5 cm (6.4 reliefs) leaves the round-off of the offset heights,
    eps x 0.065 / 7.8e-3 = 1.9e-15 (measured 1.8e-15); bound 5e-15."""
    assert shape_deviation(as_shape(H + 0.05), as_shape(H)) < 5e-15
    assert shape_deviation(as_shape(H), as_shape(H)) == 0.0


@pytest.mark.parametrize("amplitude", [1e-4, 2e-3])
def test_a_known_bump_gives_its_height_over_the_relief(amplitude: float) -> None:
    """shape = reference + a bump: the deviation is max |bump - mean(bump)| over the *reference's* relief
    (the bump's mean is removed with the shape's).  Round-off: a few eps of the 2e-2 m heights over the bump,
    eps x 2e-2 / 1e-4 = 4.4e-14 relative for the small one (measured 2.1e-14; 6.7e-16 for the large one);
    rel 1e-13."""
    bump = amplitude * np.exp(-(((X - 0.03) / 0.005) ** 2))
    expected = np.abs(bump - bump.mean()).max() / relief(H)
    assert shape_deviation(as_shape(H + bump), as_shape(H)) == pytest.approx(expected, rel=1e-13)
    # the relief is the reference's: swapping the two changes the denominator, not the numerator
    swapped = np.abs(bump - bump.mean()).max() / relief(H + bump)
    assert shape_deviation(as_shape(H), as_shape(H + bump)) == pytest.approx(swapped, rel=1e-13)


def test_a_scaled_shape_deviates_by_the_scale() -> None:
    """shape = 1.1 reference: deviation 0.1 max |ref - mean| / relief (measured 4.7e-15 off; rel 2e-14)."""
    ref = H - H.mean()
    expected = 0.1 * np.abs(ref).max() / relief(H)
    assert shape_deviation(as_shape(1.1 * H), as_shape(H)) == pytest.approx(expected, rel=2e-14)


def test_a_flat_reference_does_not_divide_by_zero() -> None:
    """A flat reference has no relief to measure against.  heapflow returns inf for a shape that differs from
    it (so `deviation < tol` fails, never a false match) and NaN for a flat shape (0/0; `< tol` fails too),
    without raising."""
    flat = as_shape(np.full(X.size, 0.02))
    assert shape_deviation(as_shape(H), flat) == math.inf
    assert math.isnan(shape_deviation(flat, flat))
    # and a flat shape against a real reference is an ordinary number: max |ref - mean| / relief
    assert shape_deviation(flat, as_shape(H)) == pytest.approx(np.abs(H - H.mean()).max() / relief(H), rel=1e-13)


def test_comoving_shape_removes_the_mean() -> None:
    # round-off of 1 m heights: eps = 2.2e-16 m (measured 2.5e-16 m); bound 1e-15 m
    np.testing.assert_allclose(comoving_shape(as_shape(H + 1.0)).values, H - H.mean(), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------
# mass_balance_error
# --------------------------------------------------------------------------

W = 1e-5  # m2/s


def test_an_exact_closed_balance_is_zero() -> None:
    """A = W t exactly: 0 up to the rounding of W t itself (measured 0)."""
    assert mass_balance_error(T, W * T, W) <= 2 * EPS


@pytest.mark.parametrize("k", [0, 3, 6])
def test_a_known_mass_defect_is_reported_relative_to_the_last_pour(k: int) -> None:
    """A_k = W t_k, except one snapshot short by a known area d: error d / (W t_last), wherever the defect is
    (the first, a middle, the last snapshot).  Round-off: the difference of two 1.3e-3 m2 areas, eps x 1.3e-3
    = 2.9e-19 m2, 2.9e-12 of d = 1e-7 m2 (measured 5.7e-13); rel 1e-11.  The 1 % short pour: measured
    1.6e-14 off; rel 1e-13."""
    d = 1e-7
    area = W * T
    area[k] -= d
    assert mass_balance_error(T, area, W) == pytest.approx(d / (W * T[-1]), rel=1e-11)
    # a mis-scaled pour: the area 1 % short everywhere shows as 1 % (the largest defect is the last one)
    assert mass_balance_error(T, 0.99 * W * T, W) == pytest.approx(0.01, rel=1e-13)


def test_nothing_poured_gives_the_absolute_area() -> None:
    """W t_last = 0: no scale to divide by, the largest area (m2) itself."""
    assert mass_balance_error([0.0, 0.0], [0.0, 3e-7], 1e-5) == pytest.approx(3e-7, rel=1e-15)
    assert mass_balance_error([0.0, 10.0], [0.0, 3e-7], 0.0) == pytest.approx(3e-7, rel=1e-15)


def test_an_open_balance_with_a_known_outflow() -> None:
    """Open cell from t_0 = 10 s: an outflow rising linearly, q = q0 + q1 (t - t_0), integrates exactly by the
    trapezoidal rule to O = q0 (t - t_0) + q1 (t - t_0)^2 / 2; storage A - A_0 = W (t - t_0) - O balances it.
    Given the outflow samples, or the integral from any start (`drained`, offset by a constant), the error is
    0 to round-off (eps x 4e-4 m2 / 1.2e-3 m2 = 7e-17 estimated, 1.8e-16 measured; bound 8e-16); a known
    storage defect d at one snapshot gives d / (W (t_last - t_0)) (eps x 1.3e-3 m2 / d = 5.7e-12 relative
    estimated, 5.7e-13 measured; rel 1e-11)."""
    q0, q1 = 2e-6, 3e-8
    tau = T - T[0]
    outflow = q0 + q1 * tau
    drained = q0 * tau + 0.5 * q1 * tau**2
    area = 4e-4 + W * tau - drained
    assert mass_balance_error(T, area, W, outflow=outflow) < 8e-16
    assert mass_balance_error(T, area, W, drained=drained + 7e-5) < 8e-16
    d = 5e-8
    short = area.copy()
    short[4] -= d
    expected = d / (W * tau[-1])
    assert mass_balance_error(T, short, W, outflow=outflow) == pytest.approx(expected, rel=1e-11)
    assert mass_balance_error(T, short, W, drained=drained) == pytest.approx(expected, rel=1e-11)
    # an outflow left out of the balance: the whole outflow shows, O(t_last) / (W (t_last - t_0)) (2.2e-16 off)
    assert mass_balance_error(T, area, W, outflow=np.zeros_like(T)) == pytest.approx(
        drained[-1] / (W * tau[-1]), rel=1e-14
    )


def test_an_open_balance_of_one_snapshot_or_none_poured_is_absolute() -> None:
    """An open cell's balance with nothing poured yet has no scale: the largest imbalance itself (m2).
    One snapshot (a run stopped at its first record) balances trivially, 0; a cell fed nothing for
    three snapshots while 2e-7 m2 drains out of a constant heap shows that 2e-7 m2 (exact sums)."""
    assert mass_balance_error([10.0], [4e-4], W, drained=[3e-6]) == 0.0
    assert mass_balance_error([10.0], [4e-4], W, outflow=[1e-6]) == 0.0
    times = [0.0, 10.0, 20.0]
    assert mass_balance_error(times, [4e-4] * 3, 0.0, drained=[0.0, 1e-7, 2e-7]) == pytest.approx(2e-7, rel=1e-15)

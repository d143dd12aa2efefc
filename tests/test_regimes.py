"""The non-steady states a run can reach, recognised on the translation residual (issue 13).

The detection (heapflow.engines.pde.trackers: residual_period, residual_trend, classify_regime)
runs on synthetic series with a known period, a known decay or known bursts (no PDE run), and on
two short runs: one that ends steady (nothing is named) and one that ends in a named state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from heapflow import load_scene, run
from heapflow.engines.pde.engine import steady_fill_time
from heapflow.engines.pde.trackers import (
    ATOL_FLOOR_SHARE,
    MAX_WINDOW,
    MIN_WINDOW,
    SteadyTranslationTracker,
    cell_outflow,
    classify_regime,
    residual_period,
    residual_trend,
)
from heapflow.model import HeapModel

INTERVAL = 10.0
T = np.arange(1, 61) * INTERVAL  # 60 checks, 10 s apart


def _series(r, t=T, bare=None):
    speed = np.ones_like(t)
    return t, np.asarray(r, dtype=float), speed, np.zeros_like(t) if bare is None else np.asarray(bare)


@pytest.mark.parametrize("period", [40.0, 70.0, 150.0])
def test_period_of_a_repeating_residual_is_recovered(period):
    # a cycle of the log residual with 5 % noise: the lag is a whole number of checks, so the period is
    # found to the nearest interval (half an interval, 5 s)
    rng = np.random.default_rng(3)
    r = 1e-3 * np.exp(0.5 * np.sin(2 * np.pi * T / period) + 0.05 * rng.standard_normal(T.size))
    found = residual_period(T, r)
    assert found is not None
    assert abs(found[0] - period) <= INTERVAL / 2
    assert found[1] >= 0.9


def test_noise_and_a_constant_have_no_period():
    # white noise: the correlation at any lag of 40 to 20 points is below 0.9 with probability ~1 - 1e-12
    rng = np.random.default_rng(4)
    assert residual_period(T, 1e-3 * np.exp(0.3 * rng.standard_normal(T.size))) is None
    assert residual_period(T, np.full(T.size, 2e-3)) is None
    # a cycle with one non-positive check (no log residual there) has no period either
    cycle = 1e-3 * np.exp(0.8 * np.sin(2 * np.pi * T / 60.0))
    assert residual_period(T, cycle) is not None
    cycle[17] = -1e-3
    assert residual_period(T, cycle) is None


def test_exponential_decay_gives_its_rate_and_the_time_to_tolerance():
    tau, tol = 500.0, 1e-6
    trend = residual_trend(T, 0.1 * np.exp(-T / tau), tol)
    assert trend.kind == "exponential"
    assert trend.rate == pytest.approx(-1 / tau, rel=1e-9)  # exact data: round-off only
    r1 = 0.1 * math.exp(-T[-1] / tau)
    assert trend.eta == pytest.approx(T[-1] + tau * math.log(r1 / tol), rel=1e-9)


def test_power_law_decay_gives_its_exponent_and_the_time_to_tolerance():
    # the Dorogovtsev-Mendes approach of a thick flow, t^-1/2
    tol = 1e-4
    trend = residual_trend(T, 0.3 * T**-0.5, tol)
    assert trend.kind == "power law"
    assert trend.rate == pytest.approx(-0.5, rel=1e-9)
    r1 = 0.3 * T[-1] ** -0.5
    assert trend.eta == pytest.approx(T[-1] * (r1 / tol) ** 2, rel=1e-9)


def test_a_cycle_is_named_periodic_with_its_period_and_speed_and_stops_the_run():
    r = 1e-3 * np.exp(0.8 * np.sin(2 * np.pi * T / 60.0))
    regime = classify_regime(*_series(r), tol=1e-6, t_end=2e4)
    assert regime is not None and regime.name == "periodic" and regime.final
    assert "every 60 s" in regime.detail and "mean speed 1 W/width" in regime.detail


def test_a_slow_relaxation_is_named_with_its_time_and_stops_only_beyond_t_end():
    tau, tol = 2000.0, 1e-6
    # a fall by only e^(590/2000) = 1.34 over the window: still relaxing while it reaches tol before t_end
    slow = classify_regime(*_series(1e-2 * np.exp(-T / tau)), tol=tol, t_end=1e5)
    assert slow is not None and slow.name == "relaxing" and not slow.final
    slow = classify_regime(*_series(1e-2 * np.exp(-T / tau)), tol=tol, t_end=1e4)
    assert slow is not None and slow.name == "at a floor" and slow.final
    r = 1e-2 * np.exp(-T / 400.0)  # by e^(590/400) = 4.4: a decay
    soon = classify_regime(*_series(r), tol=tol, t_end=1e5)
    assert soon is not None and soon.name == "relaxing" and not soon.final
    assert soon.eta == pytest.approx(T[-1] + 400.0 * math.log(r[-1] / tol), rel=1e-6)
    late = classify_regime(*_series(r), tol=tol, t_end=1e3)
    assert late is not None and late.name == "relaxing" and late.final and "beyond numerics.t_end" in late.detail


def test_bursts_without_a_period_are_intermittent():
    rng = np.random.default_rng(5)
    r = 1e-3 * np.exp(0.2 * rng.standard_normal(T.size))
    r[[7, 19, 23, 41, 52]] = 0.05  # avalanches, 50 x the median, at irregular times
    regime = classify_regime(*_series(r), tol=1e-6, t_end=2e4)
    assert regime is not None and regime.name == "intermittent" and regime.final
    assert "5 bursts" in regime.detail


def test_a_residual_that_neither_falls_nor_repeats_is_at_a_floor():
    rng = np.random.default_rng(6)
    r = 4e-3 * np.exp(0.3 * rng.standard_normal(T.size))
    regime = classify_regime(*_series(r), tol=1e-6, t_end=2e4)
    assert regime is not None and regime.name == "at a floor" and regime.final


@pytest.mark.parametrize("over", [0.5, 0.99, 1.01, 100.0])
def test_a_floor_of_the_size_atol_allows_says_so_and_how_to_tell(over):
    """The floor's median against ``ATOL_FLOOR_SHARE`` times the residual atol allows one step: within it,
    the stop reason gives the ratio and the test (a smaller atol); beyond it, or with no atol, nothing."""
    rng = np.random.default_rng(6)
    r = 4e-3 * np.exp(0.3 * rng.standard_normal(T.size))
    median = float(np.median(r))  # the window is the whole series (no idle cells)
    atol_floor = median / (over * ATOL_FLOOR_SHARE)
    regime = classify_regime(*_series(r), tol=1e-6, t_end=2e4, atol_floor=atol_floor)
    assert regime is not None and regime.name == "at a floor"
    named = "times the residual numerics.atol allows one step" in regime.detail
    assert named == (over <= 1.0)
    if named:
        ratio = float(regime.detail.split("; the floor is ")[1].split(" times")[0])
        assert ratio == pytest.approx(over * ATOL_FLOOR_SHARE, rel=5e-2)  # printed to 2 digits
        assert "a smaller numerics.atol" in regime.detail
    bare = classify_regime(*_series(r), tol=1e-6, t_end=2e4)
    assert bare is not None and "numerics.atol" not in bare.detail


def test_the_tracker_scales_atol_by_its_interval_and_the_cells_speed():
    """``atol / (interval W_side / L)``: an error of atol in one cell over one check, in W/width; 0 without atol."""
    model = HeapModel.from_scene(load_scene("lead-beads", {"numerics.nx": 40}))
    scale = model.source_flux / model.domain.length
    tracker = SteadyTranslationTracker(model, INTERVAL, 1e-6, atol=1e-5)
    assert tracker.atol_floor == pytest.approx(1e-5 / (INTERVAL * scale), rel=1e-15)
    assert SteadyTranslationTracker(model, INTERVAL, 1e-6).atol_floor == 0.0


def test_a_loose_atols_floor_is_named_as_the_time_steppings():
    """lead-beads at atol = 1e-5 m, nx 200 (docs/stability.md, "Absolute tolerance"): where every tighter
    atol ends steady, this one stops at a floor within a few times the residual atol allows a step."""
    ds = run(load_scene("lead-beads", {"numerics.nx": 200, "numerics.atol": 1e-5}), progress=False)
    reason = str(ds.attrs["stop_reason"])
    assert reason.startswith("at a floor") and "a smaller numerics.atol" in reason


def test_filling_is_named_with_the_time_to_cover_and_never_stops_the_run():
    bare = 100 - T / 10.0  # a cell covered every 10 s: all covered at t = 1000 s
    regime = classify_regime(*_series(np.full(T.size, 20.0), bare=bare), tol=1e-6, t_end=500.0, t_fill=300.0)
    assert regime is not None and regime.name == "filling" and not regime.final
    assert regime.eta == pytest.approx(1000.0, rel=1e-9)
    # the closed form's lower bound wins when it is the later one
    later = classify_regime(*_series(np.full(T.size, 20.0), bare=bare), tol=1e-6, t_end=500.0, t_fill=5e3)
    assert later is not None and later.eta == 5e3 and "beyond numerics.t_end" in later.detail


def test_too_few_checks_after_the_crater_name_nothing():
    bare = np.where(T < T[-MIN_WINDOW + 2], 5, 0)
    assert classify_regime(*_series(np.full(T.size, 1e-3), bare=bare), tol=1e-6, t_end=2e4) is None


def test_fill_time_is_the_closed_form_area_over_the_inflow():
    # lead-beads: the closed form holds 1.0e-2 m2 above its lowest point (both halves), poured at W = 1e-5 m2/s;
    # the run is steady at 1290 s, after it (a lower bound); Z0 = 10 m needs 3.2e5 s
    scene = load_scene("lead-beads", {"numerics.nx": 40})
    t_fill = steady_fill_time(scene, HeapModel.from_scene(scene))
    assert 800.0 < t_fill < 1290.0
    deep = load_scene("lead-beads", {"numerics.nx": 40, "source.drop_height": 10.0})
    assert steady_fill_time(deep, HeapModel.from_scene(deep)) > 2e5


def test_a_steady_run_names_no_other_state(tmp_path):
    ds = run(load_scene("lead-beads", {"numerics.nx": 40}), progress=False)
    assert str(ds.attrs["stop_reason"]).startswith("steady:")


def test_tracker_status_reports_the_state_and_the_estimate():
    scene = load_scene("lead-beads", {"numerics.nx": 40})
    model = HeapModel.from_scene(scene)
    tracker = SteadyTranslationTracker(model, INTERVAL, 1e-6, t_end=1e5)
    n = model.domain.n
    c = model.source_flux / model.domain.length
    x = np.arange(n) / n
    for t in np.arange(0, 80) * INTERVAL:  # a translating profile with a decaying ripple
        h = c * t + 1e-4 * np.exp(-t / 300.0) * np.cos(2 * np.pi * x)
        tracker.observe(float(t), h)
    assert tracker.regime is not None and tracker.regime.name == "relaxing"
    assert "steady at t ~" in tracker.status()


def test_a_run_without_a_terminal_writes_status_lines(capsys):
    from heapflow.driver import _StatusLines

    lines = _StatusLines(100.0, "%", "heapflow run", every=0.0)  # every check prints
    lines.n = 42.0
    lines.set_postfix_str("t = 2500 s, residual 5.1e-03 (tol 1e-06); at a floor, not steady by this trend")
    lines.update(0)
    err = capsys.readouterr().err
    assert err.startswith("heapflow run: 42% after ") and "residual 5.1e-03 (tol 1e-06)" in err
    quiet = _StatusLines(100.0, "%", "heapflow run")  # the default: nothing within the first 15 s
    quiet.update(0)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("opened", "name"), [((6400.0, 9100.0, 11800.0), "periodic"), ((6400.0, 11100.0, 13900.0), "intermittent")]
)
def test_a_crater_that_keeps_reopening_is_a_cycle(opened, name):
    # gaps 2700 and 2700 s: a period; 4700 and 2800 s (gamma = 10 at nx 200): no period yet, intermittent
    bare = np.full(T.size, 30.0)
    regime = classify_regime(*_series(np.full(T.size, 50.0), bare=bare), tol=1e-6, t_end=2e4, reopened=opened)
    assert regime is not None and regime.name == name and regime.final
    if name == "periodic":
        assert "every 2700 s" in regime.detail


def test_a_run_stops_only_when_neither_fit_reaches_the_tolerance():
    # 30 checks at t ~ 1.1e4 s falling by 1.6: the exponential reaches 1e-6 at 1.8e4 s, the power law (an
    # exponent of -13 over so short a window) at 2.5e4 s; with t_end = 2e4 the run goes on
    t = 11_000.0 + np.arange(1, 31) * INTERVAL
    r = 0.022 * np.exp(-(t - t[0]) * math.log(1.6) / (t[-1] - t[0]))
    trend = residual_trend(t, r, 1e-6)
    assert trend.eta_either < 2e4 < max(trend.eta, 2.4e4)
    regime = classify_regime(t, r, np.ones_like(t), np.zeros_like(t), tol=1e-6, t_end=2e4)
    assert regime is not None and regime.name == "relaxing" and not regime.final


@pytest.mark.slow
def test_the_complex_regime_ends_early_naming_its_state():
    """gamma = 1 at nx 40 (issue 13: to the 2 000 000-step budget before, at t = 8590 s): the crater is
    covered at about 2460 s, and 30 checks later the tracker names the state, well before t_end = 20000 s
    (2.5 s alone, 3 to 7 s on a loaded machine)."""
    scene = load_scene("lead-beads", {"material.gamma": 1.0, "numerics.nx": 40})
    ds = run(scene, progress=False)
    reason = str(ds.attrs["stop_reason"])
    assert reason.split(":")[0] in {"at a floor", "periodic", "intermittent", "relaxing"} or reason.startswith("steady")
    t = float(ds["t"][-1])
    assert steady_fill_time(scene, HeapModel.from_scene(scene)) < t < 5000.0
    if not reason.startswith("steady"):
        # a closed cell rises at W/width on average whatever its state: the mass balance holds to 1e-13
        assert "mean speed 1 W/width" in reason


# -- tests written for the mutation survivors of heapflow/engines/pde/trackers.py (docs/mutation.md) ----------


def test_a_trend_says_whether_it_falls():
    """``Trend.describe``: a falling fit names its law, a flat or rising one says it does not fall."""
    falls = residual_trend(T, 0.3 * T**-0.5, 1e-4)
    assert falls.kind == "power law" and falls.describe() == "falls as t^-0.5"
    rises = residual_trend(T, 1e-6 * T**0.5, 1e-4)
    assert rises.kind == "power law" and rises.rate == pytest.approx(0.5) and rises.describe() == "does not fall"
    decays = residual_trend(T, 0.1 * np.exp(-T / 500.0), 1e-6)
    assert decays.describe() == "falls as exp(-t / 500 s)"
    below = residual_trend(T, 1e-5 * T**-0.5, 1e-4)  # below tol already: the time is the last check's
    assert below.kind == "power law" and below.eta == pytest.approx(T[-1], rel=1e-12)
    grows = residual_trend(T, 1e-6 * np.exp(T / 300.0), 1e-4)
    assert grows.kind == "exponential" and grows.describe() == "does not fall" and math.isinf(grows.eta)
    assert residual_trend(T[:2], np.array([1e-3, 5e-4]), 1e-4).describe() == "too few checks to fit"


def test_a_power_law_that_barely_falls_reaches_the_tolerance_at_infinity():
    """``t1 (r1/tol)^(1/-rate)`` overflows a float for a rate near 0: the time is infinite, not an error (the
    tracker runs at every check of a run)."""
    trend = residual_trend(T, 1e-2 * T**-1e-4, 1e-12)
    assert trend.kind == "power law" and trend.rate < 0 and math.isinf(trend.eta)


def test_a_trend_leaves_out_zero_and_unphysical_checks():
    """``ln r`` needs ``r > 0`` and the power law ``ln t`` needs ``t > 0``: checks without them are left out,
    and the fit is that of the others; fewer than 3 left, or all at one time, is no fit."""
    r = 0.1 * np.exp(-T / 500.0)
    clean = residual_trend(T, r, 1e-6)
    dirty_r = r.copy()
    dirty_r[[3, 30]] = [0.0, -1e-3]
    dirty = residual_trend(T, dirty_r, 1e-6)
    keep = np.ones(T.size, dtype=bool)
    keep[[3, 30]] = False
    assert dirty.rate == pytest.approx(residual_trend(T[keep], r[keep], 1e-6).rate, rel=1e-12)
    assert dirty.rate == pytest.approx(clean.rate, rel=1e-9)  # exact data: the same line
    with_negative_t = residual_trend(np.concatenate(([-20.0, -10.0], T)), np.concatenate(([1.0, 1.0], r)), 1e-6)
    assert with_negative_t.rate == pytest.approx(clean.rate, rel=1e-12)
    assert residual_trend(T[:2], r[:2], 1e-6).kind == "none"
    three = residual_trend(T[:3], r[:3], 1e-6)  # three checks are enough for a line
    assert three.kind == "exponential" and three.rate == pytest.approx(-1 / 500.0, rel=1e-9)
    early = np.concatenate(([0.5], T))  # a check at t = 0.5 s counts (off the line here, so it moves the fit)
    early_r = np.concatenate(([1.0], r))
    with_early = residual_trend(early, early_r, 1e-6)
    x = early if with_early.kind == "exponential" else np.log(early)
    assert with_early.rate == pytest.approx(np.polyfit(x, np.log(early_r), 1)[0], rel=1e-12)
    assert residual_trend(np.full(5, 100.0), r[:5], 1e-6).kind == "none"


def test_a_trends_fit_statistics_are_those_of_its_line():
    """R^2 and the drop against a direct least-squares line: R^2 = 1 - SS_res / SS_tot of ``ln r``, the drop
    the fitted ``r`` at the window's start over its end; a constant residual has R^2 = 0 and drop 1."""
    rng = np.random.default_rng(8)
    y = np.log(0.1) - T / 400.0 + 0.2 * rng.standard_normal(T.size)
    trend = residual_trend(T, np.exp(y), 1e-6)
    slope, icept = np.polyfit(T, y, 1)
    fitted = icept + slope * T
    assert trend.kind == "exponential"
    assert trend.r2 == pytest.approx(1 - np.sum((y - fitted) ** 2) / np.sum((y - y.mean()) ** 2), rel=1e-12)
    assert trend.drop == pytest.approx(math.exp(-slope * (T[-1] - T[0])), rel=1e-9)
    flat = residual_trend(T, np.full(T.size, 3e-3), 1e-6)
    assert flat.r2 == 0.0 and flat.drop == pytest.approx(1.0) and math.isinf(flat.eta)


def test_the_periods_correlation_is_pearsons_on_the_overlap():
    """An independent computation: the detrended log residual against itself one period later
    (np.corrcoef on the overlap) equals the correlation residual_period reports."""
    rng = np.random.default_rng(9)
    period = 70.0
    r = 1e-3 * np.exp(0.05 * np.sin(2 * np.pi * T / period) + 0.002 * rng.standard_normal(T.size))
    found = residual_period(T, r)  # a small cycle: log-amplitude 0.05, its sum of squares over the overlap < 1
    assert found is not None and found[0] == pytest.approx(period)
    y = np.log(r)
    y = y - np.polyval(np.polyfit(T, y, 1), T)
    k = round(period / INTERVAL)
    assert found[1] == pytest.approx(float(np.corrcoef(y[:-k], y[k:])[0, 1]), rel=1e-9)


def test_a_residual_that_alternates_has_a_period_of_two_checks():
    """The shortest period looked at is two checks (high, low, high, ...), the fundamental, not its double."""
    r = 1e-3 * np.exp(0.5 * (-1.0) ** np.arange(T.size))
    found = residual_period(T, r)
    assert found is not None and found[0] == pytest.approx(2 * INTERVAL)


def test_a_smooth_drift_has_no_period():
    """A random walk of the log residual is correlated at one check's lag, and at every lag less; the first
    lag looked at is two checks, so it has no period (a lag of one check would name every smooth series)."""
    rng = np.random.default_rng(10)
    r = 1e-3 * np.exp(np.cumsum(0.05 * rng.standard_normal(T.size)))
    assert residual_period(T, r) is None


def test_a_crater_cycle_is_timed_by_its_last_two_gaps():
    """Four reopenings: the first gap differs, the last two agree, so the cycle is periodic with the last gap
    (the period printed), and with the last two disagreeing intermittent, however the first two compare."""
    r = np.full(T.size, 1e-3)
    t0 = T[0]
    # gaps 90, 50, 190, 200 s: the last two agree to 5 % (within PERIOD_AGREEMENT), no earlier pair does
    periodic = classify_regime(*_series(r), tol=1e-6, t_end=2e4, reopened=list(t0 + np.array([10, 100, 150, 340, 540])))
    assert periodic is not None and periodic.name == "periodic"
    assert "reopens every 200 s" in periodic.detail
    last_three = ", ".join(f"{x:g}" for x in t0 + np.array([150, 340, 540]))
    assert f"avalanches at t = {last_three} s" in periodic.detail
    irregular = classify_regime(*_series(r), tol=1e-6, t_end=2e4, reopened=[t0 + 10, t0 + 210, t0 + 410, t0 + 500])
    assert irregular is not None and irregular.name == "intermittent"


def test_a_filling_that_does_not_progress_gives_no_time():
    """Idle cells that grow in number (a crater widening, slowly) or stay put: no time to cover them."""
    for bare in (10 + 0.05 * np.arange(T.size), np.full(T.size, 10.0)):
        regime = classify_regime(*_series(np.full(T.size, 20.0), bare=bare), tol=1e-6, t_end=5e4)
        assert regime is not None and regime.name == "filling" and math.isinf(regime.eta)


def test_the_window_starts_after_the_last_idle_check_and_its_numbers_are_the_windows():
    """After the crater is covered the state is named on the checks since (the first one with no idle cell):
    "since t = ...", the periods counted over that window, the bursts' spacing and the mean speed of it."""
    covered = 14  # checks 0 .. 13 have idle cells: the window is 150 to 600 s, 7.5 periods (7.33 from 160 s)
    bare = np.where(np.arange(T.size) < covered, 4, 0)
    since = T[covered]
    speed = np.where(np.arange(T.size) < covered, 7.0, 1.0)  # the filling's checks do not count
    r = 1e-3 * np.exp(0.8 * np.sin(2 * np.pi * T / 60.0))
    periodic = classify_regime(T, r, speed, bare, tol=1e-6, t_end=2e4)
    assert periodic is not None and periodic.name == "periodic"
    assert f"since t = {since:g} s" in periodic.detail
    assert f"over {(T[-1] - since) / 60.0:.0f} periods" in periodic.detail
    assert "mean speed 1 W/width" in periodic.detail
    rng = np.random.default_rng(5)
    r = 1e-3 * np.exp(0.2 * rng.standard_normal(T.size))
    r[[20, 29, 41, 52]] = 0.05  # (and none before the window: a burst in the filling does not count)
    bursts = classify_regime(T, r, speed, bare, tol=1e-6, t_end=2e4)
    assert bursts is not None and bursts.name == "intermittent" and "4 bursts" in bursts.detail
    assert f"one every {(T[-1] - since) / 4:.3g} s on average" in bursts.detail


def _tracker(tol=1e-6, confirm=3, nx=40, boundary="walls"):
    scene = load_scene("lead-beads", {"numerics.nx": nx, "cell.boundary": boundary})
    model = HeapModel.from_scene(scene)
    return model, SteadyTranslationTracker(model, INTERVAL, tol, confirm=confirm, t_end=1e5)


def _watched(**kwargs):
    """A tracker (:func:`_tracker`'s keywords) that has seen a bare floor at t = 0, with its grid: ``(tracker,
    n cells, the closed cell's speed c = W_side / L in m/s, the cells' places x in [0, 1))``."""
    model, tracker = _tracker(**kwargs)
    n = model.domain.n
    tracker.observe(0.0, np.zeros(n))
    return tracker, n, model.source_flux / model.domain.length, np.arange(n) / n


def _uneven_rise(c, x):
    """One check interval's rise at W/width, uneven by 1e-3 of it across the cells: never steady."""
    return c * INTERVAL * (1.0 + 1e-3 * np.cos(2 * np.pi * x))


def test_the_tracker_is_steady_after_confirm_uniform_checks_from_the_first_of_them():
    """``observe``: dh/dt uniform to ``tol`` at ``confirm`` checks in a row is steady, and ``steady_time`` is
    the check before the first of them (where the uniform rise began); one uneven check starts the count anew."""
    model, tracker = _tracker()
    c = model.source_flux / model.domain.length
    x = np.arange(model.domain.n) / model.domain.n
    ripple = 1e-4 * np.cos(2 * np.pi * x)
    # the ripple's weight at each check: a check's rise is uneven where it changes (t = 10 to 40 s and 70 s)
    weight = [0, 1, 0, 1, 0, 0, 0, 1, 1, 1, 1, 1]
    reached = [tracker.observe(k * INTERVAL, c * k * INTERVAL + w * ripple) for k, w in enumerate(weight)]
    # uniform at 50 and 60 s (two in a row), uneven at 70 s, uniform at 80, 90, 100 s: steady at 100 s, the
    # uniform rise since t = 70 s
    assert reached.index(True) == 10
    assert tracker.reached and tracker.steady_time == 70.0
    assert tracker.fraction() == 1.0


def test_the_trackers_progress_is_the_spreads_log_fall_then_the_confirmations():
    """``fraction``: ``SPREAD_SHARE`` of the way is the spread's fall, on a log scale, from the largest seen
    to ``tol``; the rest the steady checks in a row."""
    tracker, n, c, x = _watched(tol=1e-6)
    bump = np.cos(2 * np.pi * x)
    h = np.zeros(n)
    for k, spread in enumerate((1e-2, 1e-4)):  # the spread of the rise over each interval, in W/width
        amp = spread * c * INTERVAL  # a cosine over whole periods: mean 0, max |rate - mean| = amp / INTERVAL
        h = h + c * INTERVAL + amp * bump
        tracker.observe((k + 1) * INTERVAL, h)
    assert tracker.spread == pytest.approx(1e-4, rel=1e-6)
    share = SteadyTranslationTracker.SPREAD_SHARE
    assert tracker.fraction() == pytest.approx(share * math.log(1e-2 / 1e-4) / math.log(1e-2 / 1e-6), rel=1e-6)
    h = h + c * INTERVAL  # uniform: one steady check of three
    tracker.observe(3 * INTERVAL, h)
    assert tracker.fraction() == pytest.approx(share + (1 - share) / 3, rel=1e-9)
    # the spread's fall is most of the way, not all of it: under 1 until the confirmations
    assert 0.5 < share < 1.0
    steps = [tracker.fraction()]
    for k in (4, 5):
        h = h + c * INTERVAL
        tracker.observe(k * INTERVAL, h)
        steps.append(tracker.fraction())
    assert steps[0] < steps[1] < 1.0 == steps[2]


def test_a_reopening_needs_a_tenth_of_the_cells_and_three_at_least():
    """``_classify``: cells falling idle between two checks count as a reopening when they are a tenth of
    the cells or more and at least ``REOPEN_CELLS``; after the first ``MIN_WINDOW`` checks only."""
    tracker, n, c, _ = _watched(nx=100)  # 50 computed cells: a tenth is 5, above REOPEN_CELLS
    h, t = np.zeros(n), 0.0

    def rise(idle):
        nonlocal h, t
        step = np.full(n, c * INTERVAL)
        step[:idle] = 0.0
        h = h + step
        t += INTERVAL
        tracker.observe(t, h)

    for _ in range(MIN_WINDOW + 1):
        rise(0)
    rise(4)  # one cell short of a tenth: no reopening
    assert tracker.reopened == []
    rise(0)
    rise(5)
    assert tracker.reopened == [t]
    # on a coarse grid a tenth is under REOPEN_CELLS: 2 cells of 20 are no reopening, 3 are
    tracker, n, c, _ = _watched(nx=40)
    h, t = np.zeros(n), 0.0
    for _ in range(MIN_WINDOW + 1):
        rise(0)
    rise(2)
    assert tracker.reopened == []
    rise(0)
    rise(3)
    assert tracker.reopened == [t]


def test_the_state_is_named_anew_once_the_crater_is_covered():
    """``_classify`` names the state at once (not at its every-fifth check) when the last idle cell rises:
    a filling that is over is not shown as filling while the checks after it gather."""
    tracker, n, c, x = _watched()
    h = np.zeros(n)
    for k in range(1, MIN_WINDOW + 7):
        step = _uneven_rise(c, x)
        step[:1] = 0.0  # one idle cell (the last of a crater)
        h = h + step
        tracker.observe(k * INTERVAL, h)
    assert tracker.regime is not None and tracker.regime.name == "filling"
    h = h + _uneven_rise(c, x)  # every cell rises
    tracker.observe((MIN_WINDOW + 7) * INTERVAL, h)
    assert tracker.regime is None  # too few checks since the covering to name a state yet


def test_an_open_cell_short_of_its_outflow_counts_its_checks_anew():
    """An open cell whose level stands for ``confirm`` checks but whose outflow is not the inflow is not
    stopped: the count starts again from zero, and the next ``confirm`` standing checks are steady again."""
    from types import SimpleNamespace

    model, tracker = _tracker(boundary="open")
    n = model.domain.n
    state = np.zeros((3, n))  # a bare floor: no outflow, while W pours in
    for k in range(tracker.confirm + 1):
        tracker.observe(k * INTERVAL, state[0])
    assert tracker.reached
    tracker.handle(SimpleNamespace(data=state), tracker.confirm * INTERVAL)  # not stationary: goes on
    assert not tracker.reached and not tracker.stationary
    k = tracker.confirm
    for _ in range(tracker.confirm - 1):
        k += 1
        assert not tracker.observe(k * INTERVAL, state[0])
    assert tracker.observe((k + 1) * INTERVAL, state[0])


def test_the_state_is_named_at_every_fifth_check_between_events(monkeypatch):
    """Between reopenings and coverings the window's analysis runs at every ``CLASSIFY_EVERY``-th check
    (a few ms each on a full window), not at every check."""
    import heapflow.engines.pde.trackers as trackers

    calls: list[tuple[int, bool]] = []  # (checks in the window, a state named)
    real = trackers.classify_regime

    def counting(*args, **kwargs):
        regime = real(*args, **kwargs)
        calls.append((len(args[0]), regime is not None))
        return regime

    monkeypatch.setattr(trackers, "classify_regime", counting)
    tracker, n, c, x = _watched()
    h = np.zeros(n)
    for k in range(1, 3 * MIN_WINDOW):
        h = h + _uneven_rise(c, x)  # every cell rising: a floor
        tracker.observe(k * INTERVAL, h)
    assert tracker.regime is not None and tracker.regime.name == "at a floor"
    first = next(i for i, (_, found) in enumerate(calls) if found)
    after = [m for m, _ in calls[first + 1 :]]  # once the state has a name
    assert len(after) >= 5 and all(m % SteadyTranslationTracker.CLASSIFY_EVERY == 0 for m in after)


def test_a_reopening_names_the_state_at_once():
    """The third reopening makes a cycle (periodic or intermittent): the tracker names it at that check,
    not at its next every-fifth one."""
    tracker, n, c, x = _watched(nx=100)
    h, t = np.zeros(n), 0.0
    idle_at = {MIN_WINDOW + 2, 2 * MIN_WINDOW + 5, 3 * MIN_WINDOW + 9}  # avalanches: 10 of 50 cells stop
    for k in range(1, 3 * MIN_WINDOW + 10):
        step = _uneven_rise(c, x)
        if k in idle_at:
            step[:10] = 0.0
        h, t = h + step, t + INTERVAL
        tracker.observe(t, h)
        if k in idle_at:
            assert tracker.reopened[-1] == t
    assert len(tracker.reopened) == 3
    assert tracker.regime is not None and tracker.regime.name in ("periodic", "intermittent")
    # every check rises at W/width on average but the three avalanches' (10 idle cells of 50: 0.8 of it, to
    # the 1e-3 ripple on the cells that rise)
    speeds = np.array([sp for _, _, sp, _ in tracker._series])
    assert speeds.min() == pytest.approx(0.8, rel=1e-3) and speeds.max() == pytest.approx(1.0, rel=1e-9)
    assert f"mean speed {np.mean(speeds[-MAX_WINDOW:]):.6g} W/width" in tracker.regime.detail


@pytest.mark.parametrize("position", ["center", "side"])
def test_the_outflow_is_what_the_volume_balance_says_leaves(position):
    """``cell_outflow`` from the state against the balance of the right-hand side: the computed cells gain
    ``W_side - q_edge`` (a centre pour loses ``2 q_edge`` over both edges), with an energy-dependent jump
    length, under which the edge's g as the flow sees it depends on e as well as g."""
    scene = load_scene(
        "lead-beads",
        {
            "numerics.nx": 40,
            "cell.boundary": "open",
            "source.position": position,
            "material.jump_law": "energy",
            "material.jump_growth": 0.5,
        },
    )
    model = HeapModel.from_scene(scene)
    n, dx = model.domain.n, model.domain.dx
    x = (np.arange(n) + 0.5) / n
    state = np.stack((0.02 * (1.2 - x), 0.01 * (1.0 + x), 2e-3 * (1.0 - x)))  # steep at the edge: it flows
    gain = float(model.evolution_rate(state)[0].sum()) * dx
    q_edge = model.source_flux - gain
    assert q_edge > 0.1 * model.source_flux
    mirrored = 2.0 if model.domain.mirrored else 1.0
    assert cell_outflow(model, state) == pytest.approx(mirrored * q_edge, rel=1e-9)

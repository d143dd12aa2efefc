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
    MIN_WINDOW,
    SteadyTranslationTracker,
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

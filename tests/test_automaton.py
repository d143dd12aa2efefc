"""The lattice automaton: rules checked by hand, determinism, conservation, walls and open edges."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from heapflow import load_scene, run
from heapflow.engines.automaton import NOISE, Automaton


def hand_automaton(
    columns: int,
    e0: float,
    centre: bool = False,
    open_edge: bool = False,
    noise: str = "none",
    amplitude: float = 0.0,
    seed: int = 1,
) -> Automaton:
    """Units where the height step is 1 and u = 1, r = 1/2: every number below is exact in binary."""
    params = np.array([e0, 0.5, 1.0, 1.0, float(centre), float(open_edge), float(NOISE[noise]), amplitude])
    return Automaton(
        columns,
        params,
        1.0,
        np.zeros(columns, dtype=np.int64),
        np.array([seed], dtype=np.uint64),
        np.zeros(3, dtype=np.int64),
    )


def test_small_side_pour_by_hand() -> None:
    """Side pour, 3 columns, wall, e0 = 4, u = 1, r = 1/2, steps of 1:

    grain 1: 0 -> 1 arriving with 2, 1 -> 2 arriving with 1 (= u, allowed), wall: stops on 2   [0, 0, 1]
    grain 2: 0 -> 1 with 2; 1 -> 2 would arrive with (2 - 1)/2 = 0.5 < 1: stops on 1           [0, 1, 1]
    grain 3: 0 -> 1 with (4 - 1)/2 = 1.5; 1 -> 2 would give 0.75: stops on 1                   [0, 2, 1]
    grain 4: 0 -> 1 with (4 - 2)/2 = 1; 1 -> 2 with (1 + 1)/2 = 1; wall: stops on 2           [0, 2, 2]
    grain 5: 0 -> 1 would give (4 - 2)/2 = 1, allowed; 1 -> 2 gives 0.5: stops on 1            [0, 3, 2]
    grain 6: 0 -> 1 would give (4 - 3)/2 = 0.5 < 1: it cannot climb that far, stops on 0       [1, 3, 2]
    """
    auto = hand_automaton(3, 4.0)
    expected = [[0, 0, 1], [0, 1, 1], [0, 2, 1], [0, 2, 2], [0, 3, 2], [1, 3, 2]]
    jumps = [2, 1, 1, 2, 1, 0]
    for grain in range(6):
        before = auto.jumps
        auto.pour(1)
        assert auto.heights.tolist() == expected[grain], grain
        assert auto.jumps - before == jumps[grain], grain
    assert auto.outflow == 0


def test_open_edge_by_hand() -> None:
    """Two columns, open edge: 0 -> 1 arriving with 2, off the edge onto the floor with 1: it leaves.
    With the last column 1 high, the jump down adds energy; a grain too slow stops on the edge column."""
    auto = hand_automaton(2, 4.0, open_edge=True)
    auto.pour(1)
    assert auto.heights.tolist() == [0, 0] and auto.outflow == 1 and auto.jumps == 2
    slow = hand_automaton(2, 1.0, open_edge=True)  # 0 -> 1 would arrive with 0.5: stays on 0
    slow.pour(1)
    assert slow.heights.tolist() == [1, 0] and slow.outflow == 0
    slow.pour(1)  # now 0 -> 1 arrives with (1 + 1)/2 = 1, then off the edge with 0.5 < 1: stops on 1
    assert slow.heights.tolist() == [1, 1] and slow.outflow == 0


def test_wall_stops_grains_at_the_last_column() -> None:
    auto = hand_automaton(1 + 1, 100.0)  # far more energy than needed: still stops against the wall
    auto.pour(3)
    assert auto.heights.tolist() == [0, 3]


CONFIGS = {
    "centre-walls": {},
    "side-walls": {"source.position": "side"},
    "side-open": {"source.position": "side", "cell.boundary": "open", "source.drop_height": 1.08e-3},
    "centre-open": {"cell.boundary": "open"},
    "threshold-noise": {"automaton.noise": "threshold", "automaton.noise_amplitude": 0.3},
    "jump-noise": {"automaton.noise": "jump", "automaton.noise_amplitude": 0.2},
    "jump-noise-open": {"automaton.noise": "jump", "automaton.noise_amplitude": 0.2, "cell.boundary": "open"},
}


@pytest.mark.parametrize("case", list(CONFIGS))
def test_grain_count_is_conserved(case: str) -> None:
    scene = load_scene("lead-beads", {"engine": "automaton", **CONFIGS[case]})
    auto = Automaton.from_scene(scene)
    auto.pour(20_000)
    assert auto.poured == 20_000
    assert int(auto.heights.sum()) + auto.outflow == auto.poured
    if scene.cell.boundary == "walls":
        assert auto.outflow == 0
    else:
        assert auto.outflow > 0


@pytest.mark.parametrize("case", list(CONFIGS))
def test_deterministic_for_a_seed(case: str) -> None:
    def heights(seed: int, batches: tuple[int, ...]) -> np.ndarray:
        auto = Automaton.from_scene(
            load_scene("lead-beads", {"engine": "automaton", "automaton.seed": seed, **CONFIGS[case]})
        )
        for b in batches:
            auto.pour(b)
        return auto.heights.copy()

    a = heights(7, (5000,))
    np.testing.assert_array_equal(a, heights(7, (5000,)))
    np.testing.assert_array_equal(a, heights(7, (1234, 3766)))  # batching does not change the stream
    if case in ("centre-walls", "threshold-noise", "jump-noise"):  # the seed matters (an open heap forgets it)
        assert not np.array_equal(a, heights(8, (5000,)))


def test_centre_pour_is_fair() -> None:
    """Left or right with probability 1/2: the halves' masses differ by less than 4 binomial sigmas."""
    auto = Automaton.from_scene(load_scene("lead-beads", {"engine": "automaton", "automaton.seed": 3}))
    auto.pour(40_000)
    half = auto.columns // 2
    left, right = int(auto.heights[:half].sum()), int(auto.heights[half:].sum())
    assert abs(left - right) < 4 * np.sqrt(40_000)


def test_open_side_pour_slope_locks_to_a_lattice_slope() -> None:
    """With r = 1/2, u = 1.08 mm and steps of delta = 2 mm, one step per column is the only stationary
    slope (a flat step traps the grains that arrive there; see docs/model.md), whatever theta_c says."""
    scene = load_scene(
        "lead-beads",
        {"engine": "automaton", "source.position": "side", "cell.boundary": "open", "source.drop_height": 1.08e-3},
    )
    auto = Automaton.from_scene(scene)
    auto.pour(20_000)
    inner = np.diff(auto.heights[5:-5])
    np.testing.assert_array_equal(inner, -1)


def test_run_writes_the_common_schema(tmp_path) -> None:
    scene = load_scene(
        "lead-beads", {"engine": "automaton", "automaton.grains": 100_000, "automaton.snapshot_every": 5000}
    )
    ds = run(scene, tmp_path / "auto.nc")
    assert ds.sizes["t"] == 21 and ds["height"].dims == ("t", "x") and ds.sizes["x"] == 100
    grain_time = scene.material.jump_length**2 / scene.source.flux
    np.testing.assert_allclose(ds["t"].values, np.arange(21) * 5000 * grain_time)
    area = ds["height"].sum("x").values * scene.material.jump_length
    np.testing.assert_allclose(area, scene.source.flux * ds["t"].values, rtol=1e-12)
    assert float(ds["translation_speed"]) == pytest.approx(scene.source.flux / scene.cell.width, rel=1e-12)
    assert "steady_shape" in ds and ds.attrs["engine"] == "automaton"
    assert ds.attrs["unavailable_variables"] == "energy"
    with xr.open_dataset(tmp_path / "auto.nc") as back:
        assert int(back.attrs["grains_poured"]) == 100_000


def test_centre_pour_keeps_the_halves_together() -> None:
    """Landing on either central column and going either way couples the halves: the heights either
    side of the source differ by a few grains, not by the sqrt(grains) ~ 450 of two independent piles."""
    auto = Automaton.from_scene(load_scene("lead-beads", {"engine": "automaton", "source.drop_height": 1.08e-3}))
    auto.pour(200_000)
    half = auto.columns // 2
    assert abs(int(auto.heights[half - 1]) - int(auto.heights[half])) <= 5


def test_slow_grains_at_the_centre_build_a_heap_not_a_tower() -> None:
    """Z0 = u: grains go downhill from the top, so the centre stays within a step or two of its
    neighbours instead of rising as a two-column tower (docs/model.md, automaton rule 1)."""
    auto = Automaton.from_scene(load_scene("lead-beads", {"engine": "automaton", "source.drop_height": 1.08e-3}))
    auto.pour(100_000)
    half = auto.columns // 2
    assert int(auto.heights[half]) - int(auto.heights[half + 2]) <= 4
    assert int(auto.heights[half - 1]) - int(auto.heights[half - 3]) <= 4


@pytest.mark.parametrize("height_step", [1.0, 0.5, 0.1, 1 / 16])
@pytest.mark.parametrize("case", ["centre-walls", "side-open", "jump-noise-open"])
def test_grain_count_is_conserved_at_every_height_step(case: str, height_step: float) -> None:
    """poured = in the cell + out, whatever the grain's height a = height_step * delta; the heights are a per grain."""
    scene = load_scene("lead-beads", {"engine": "automaton", "automaton.height_step": height_step, **CONFIGS[case]})
    auto = Automaton.from_scene(scene)
    auto.pour(20_000)
    assert auto.poured == 20_000 and int(auto.heights.sum()) + auto.outflow == auto.poured
    assert auto.step == height_step * scene.material.jump_length
    np.testing.assert_array_equal(auto.height(), auto.heights * auto.step)


def test_default_height_step_is_the_square_grain() -> None:
    """height_step = 1 (the default) gives a = delta exactly: the paper's automaton, bit for bit."""
    scene = load_scene("lead-beads", {"engine": "automaton"})
    assert scene.automaton.height_step == 1.0
    auto = Automaton.from_scene(scene)
    assert auto.step == scene.material.jump_length and auto.params[3] == scene.material.jump_length


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5])
def test_height_step_outside_zero_one_is_refused(bad: float) -> None:
    from heapflow.scene import SceneError

    with pytest.raises(SceneError, match=r"automaton\.height_step"):
        load_scene("lead-beads", {"engine": "automaton", "automaton.height_step": bad})


def test_time_per_grain_is_its_area_over_the_flux(tmp_path) -> None:
    """A grain is an area a * delta: t = grains * a * delta / W, and the heap's area is W t."""
    a = 0.25
    scene = load_scene(
        "lead-beads",
        {
            "engine": "automaton",
            "automaton.height_step": a,
            "automaton.grains": 40_000,
            "automaton.snapshot_every": 4000,
        },
    )
    ds = run(scene, tmp_path / "auto.nc")
    delta = scene.material.jump_length
    np.testing.assert_allclose(ds["t"].values, np.arange(11) * 4000 * a * delta * delta / scene.source.flux)
    area = ds["height"].sum("x").values * delta
    np.testing.assert_allclose(area, scene.source.flux * ds["t"].values, rtol=1e-12)


def open_slope(r: float, height_step: float, columns: int = 40) -> float:
    """The stationary slope of a side-poured open heap (Z0 = u), as experiments/automaton_height_step.py fits it."""
    u, delta = 1.08e-3, 2e-3
    scene = load_scene(
        "lead-beads",
        {
            "engine": "automaton",
            "material.restitution": r,
            "cell.width": columns * delta,
            "source.position": "side",
            "cell.boundary": "open",
            "source.drop_height": u,
            "automaton.height_step": height_step,
        },
    )
    return Automaton.from_scene(scene).stationary_slope(round(20 * columns * columns / height_step), delta, samples=10)


@pytest.mark.parametrize("r", [0.5, 0.7])
def test_slope_approaches_theta_c_as_the_height_step_shrinks(r: float) -> None:
    """The lattice slope stays at or above theta_c = (1-r)u/(r delta) and within about one step per column
    (a/delta) of it, so it tends to theta_c as a -> 0 (docs/model.md, the height step)."""
    theta_c = (1 - r) * 1.08e-3 / (r * 2e-3)
    excess = []
    for a in (1.0, 0.25, 1 / 16):
        slope = open_slope(r, a)
        assert theta_c - 1e-3 <= slope <= theta_c + 1.05 * a, (a, slope)
        excess.append(slope - theta_c)
    assert excess[2] <= excess[1] < excess[0] and excess[2] < 0.2 * excess[0]  # a staircase: plateaus in a too

"""The automaton's pour against its rules written out by hand (issue 19: the mutation run's survivors
in heapflow/engines/automaton.py).

``hand_pour`` follows the rules as the module documents them, in plain Python with the same
random stream (xorshift64* written with Python ints): a grain lands at the source (the centre
column, one of the two middle ones at random for an even count, or column 0 for a side pour) with
the energy e0; at the centre it goes to the lower neighbour (a coin toss when level); each jump to
the next column (two columns with probability ``amplitude`` under jump noise) arrives with
``r (e + (h_c - h_next) a)`` and is made only if that is at least u; a grain that would leave the
cell stops against a wall or falls off an open edge.  Heights, jumps and outflow are integers, so
the compiled pour must agree grain for grain, exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from heapflow import load_scene, run
from heapflow.engines.automaton import NOISE, Automaton, AutomatonEngine, pour

MASK = 2**64 - 1


def draw(state: int) -> tuple[int, float]:
    """One xorshift64* draw (shifts 12, 25, 27; multiplier 2685821657736338717; top 53 bits)."""
    x = state
    x ^= x >> 12
    x ^= (x << 25) & MASK
    x ^= x >> 27
    return x, (((x * 2685821657736338717) & MASK) >> 11) / 2.0**53


def hand_pour(
    n: int, grains: int, state: int, *, centre: bool, open_edge: bool, jump_noise: float = 0.0
) -> tuple[list[int], list[int]]:
    """Heights and ``[poured, jumps, outflow]`` after ``grains`` grains; e0 = 3, r = 0.6, u = 1, a = 1."""
    e0, r, u, a = 3.0, 0.6, 1.0, 1.0
    h = [0] * n
    counts = [0, 0, 0]
    for _ in range(grains):
        if centre:
            state, x = draw(state)
            c = (n - 1) // 2 if x < 0.5 else n // 2
            left = h[c - 1] if c >= 1 else h[c]  # a wall beyond the first column: level with it
            right = h[c + 1] if c + 1 <= n - 1 else h[c]
            if left != right:
                step = -1 if left < right else 1
            else:
                state, x = draw(state)
                step = -1 if x < 0.5 else 1
        else:
            c, step = 0, 1
        e = e0
        while True:
            length = 1
            if jump_noise > 0.0:
                state, x = draw(state)
                length = 2 if x < jump_noise else 1
            nxt = c + step * length
            outside = not 0 <= nxt < n
            if outside and not open_edge:
                h[c] += 1
                break
            arrival = r * (e + (h[c] - (0 if outside else h[nxt])) * a)
            if arrival < u:
                h[c] += 1
                break
            counts[1] += 1
            if outside:
                counts[2] += 1
                break
            e, c = arrival, nxt
        counts[0] += 1
    return h, counts


def compiled_pour(
    n: int, grains: int, state: int, *, centre: bool, open_edge: bool, jump_noise: float = 0.0
) -> tuple[list[int], list[int]]:
    noise = NOISE["jump"] if jump_noise > 0.0 else NOISE["none"]
    params = np.array([3.0, 0.6, 1.0, 1.0, float(centre), float(open_edge), float(noise), jump_noise])
    heights = np.zeros(n, dtype=np.int64)
    counts = np.zeros(3, dtype=np.int64)
    pour(heights, grains, np.array([state], dtype=np.uint64), params, counts)
    return heights.tolist(), counts.tolist()


@pytest.mark.parametrize("n", [2, 3, 4, 7])
@pytest.mark.parametrize("open_edge", [False, True])
def test_a_centre_pour_into_a_few_columns_follows_the_rules(n: int, open_edge: bool) -> None:
    """Two to seven columns: the middle columns are next to the walls, so which neighbour a grain
    compares with at column 1 (and at the last) decides its direction: 400 grains, exactly."""
    state = 0x2545F4914F6CDD1D
    hand = hand_pour(n, 400, state, centre=True, open_edge=open_edge)
    assert compiled_pour(n, 400, state, centre=True, open_edge=open_edge) == hand
    assert hand[1][0] == 400 and sum(hand[0]) + hand[1][2] == 400  # every grain stays or leaves


@pytest.mark.parametrize("centre", [False, True])
def test_jump_noise_makes_double_jumps_with_its_probability(centre: bool) -> None:
    """Jump noise, amplitude 0.15: the pour against the hand one grain for grain; and the amplitude is
    the probability of a double jump, not its complement: with it, the grains jump further than with
    1 - amplitude, whose pour differs."""
    state = 0x9E3779B97F4A7C15
    hand = hand_pour(12, 500, state, centre=centre, open_edge=False, jump_noise=0.15)
    assert compiled_pour(12, 500, state, centre=centre, open_edge=False, jump_noise=0.15) == hand
    assert hand != hand_pour(12, 500, state, centre=centre, open_edge=False, jump_noise=0.85)


@pytest.mark.parametrize("position", ["center", "side"])
def test_the_automaton_slope_points_downhill_away_from_its_source(position: str) -> None:
    """The written slope is -dh/d(distance from the source): for a centre pour it changes sign at the
    cell's centre, x = width / 2 (the scene's source, independent of the engine's grid), for a side
    pour it is -dh/dx everywhere; checked against np.gradient of the written heights by hand."""
    over = {"engine": "automaton", "automaton.grains": 3000, "automaton.snapshot_every": 3000}
    scene = load_scene("lead-beads", {**over, "source.position": position})
    ds = run(scene)
    h, x = ds["height"].values[-1], ds["x"].values
    source = scene.cell.width / 2 if position == "center" else 0.0
    expected = np.where(x < source, 1.0, -1.0) * np.gradient(h, x)
    np.testing.assert_allclose(ds["slope"].values[-1], expected, rtol=0, atol=1e-12)
    assert AutomatonEngine(scene).grid.source_x == pytest.approx(source, rel=1e-15, abs=0)
    if position == "center":  # a heap on both sides of the centre: the slope is mostly >= 0 on both
        assert np.mean(expected[x < source] > 0) > 0.5 and np.mean(expected[x > source] > 0) > 0.5
    assert Automaton.from_scene(scene).columns == x.size

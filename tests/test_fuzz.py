"""Random and malformed scenes, to the loader and to the CLI: accepted, or refused in one line naming the key."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from heapflow import SceneError, load_scene
from heapflow.scene import SCHEMA, TOP_LEVEL

KEYS = [f"{section}.{key}" for section, specs in SCHEMA.items() for key in specs] + list(TOP_LEVEL)
JUNK_KEYS = st.sampled_from(
    [
        "material.restitutoin",
        "materal.gamma",
        "numerics",
        "source.",
        ".flux",
        "x.y.z",
        "cell.width.extra",
        "OUTPUT.interval",
    ]
)
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.text(max_size=12),
    st.booleans(),
    st.none(),
    st.lists(st.sampled_from(["height", "energy", "slope", "critical_slope", "hieght", ""]), max_size=5),
    st.sampled_from(
        [
            "center",
            "side",
            "walls",
            "open",
            "tracking",
            "fixed",
            "auto",
            "pde",
            "automaton",
            "none",
            "jump",
            "threshold",
            "euler",
        ]
    ),
)
OVERRIDES = st.dictionaries(st.one_of(st.sampled_from(KEYS), JUNK_KEYS), VALUES, max_size=4)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides=OVERRIDES)
def test_loader_accepts_or_refuses_in_one_line(overrides: dict) -> None:
    try:
        scene = load_scene("lead-beads", overrides)
    except SceneError as exc:
        message = str(exc)
        assert "\n" not in message
        assert message.split(":")[0].strip(), message
        named = [k for k in overrides if message.startswith(str(k))]
        assert named or message.startswith(("numerics.nx", "source.radius", "cell.width")), message
        return
    for key, value in overrides.items():
        got = scene.get(key)
        if isinstance(value, float) and math.isfinite(value):
            assert got == value
        elif isinstance(value, str):
            assert got == value


def toml_text(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, list):
        return "[" + ", ".join(f'"{v}"' for v in value) + "]"
    if value is None:
        return ""
    return str(value)


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(overrides=st.dictionaries(st.one_of(st.sampled_from(KEYS), JUNK_KEYS), VALUES, min_size=1, max_size=3))
def test_cli_accepts_or_refuses_in_one_line(cli, tmp_path_factory: pytest.TempPathFactory, overrides: dict) -> None:
    """Through heapflow.cli.main in-process (the `cli` fixture captures stdout and stderr at the file
    descriptors and prints warnings as a fresh interpreter would); each example writes to its own folder."""
    out = tmp_path_factory.mktemp("cli-fuzz") / "s.nc"
    args = ["steady", "lead-beads", "-o", str(out), "--overwrite"]
    for key, value in overrides.items():
        args += ["--set", f"{key}={toml_text(value)}"]
    assume(not any("\x00" in a for a in args))  # no shell can pass a NUL byte in an argument
    proc = cli(*args)
    assert "Traceback" not in proc.stderr, proc.stderr
    if proc.returncode == 0:
        return
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heapflow: error: "), proc.stderr


LEAD_TOML = (
    __import__("pathlib").Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "lead-beads.toml"
).read_text()


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(cut=st.integers(0, len(LEAD_TOML)), insert=st.text(max_size=20), drop=st.integers(0, 40))
def test_malformed_scene_files_are_refused_in_one_line(tmp_path_factory, cut: int, insert: str, drop: int) -> None:
    """Splice random text into a good scene file: it loads, or it is refused with one line."""
    path = tmp_path_factory.mktemp("fuzz") / "scene.toml"
    path.write_text(LEAD_TOML[:cut] + insert + LEAD_TOML[cut + drop :], encoding="utf-8")
    try:
        load_scene(path)
    except SceneError as exc:
        assert "\n" not in str(exc)

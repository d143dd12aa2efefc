"""Random and malformed scenes, to the loader and to the CLI: accepted, or refused in one line naming the key."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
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
# about 1 in 40 random examples is accepted: these make sure the accepted file is checked in every run (the real,
# complex and energy-law cases), and a refusal naming a key that is fine alone (cell.width's bound)
@example(overrides={"material.restitution": 0.8, "source.drop_height": 0.01})
@example(overrides={"material.gamma": 1.0, "numerics.nx": 30})
@example(overrides={"material.jump_law": "energy", "material.jump_growth": 0.1, "numerics.nx": 30})
@example(overrides={"material.jump_length": 379.0})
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
        check_steady_file(out, overrides)
        return
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heapflow: error: "), proc.stderr
    # the one line names the key it refuses: one of those set (a key that is fine alone but breaks a bound set by
    # another, cell.width at 2 jump lengths, names the other one as well)
    body = lines[0].removeprefix("heapflow: error: ")
    assert any(body.startswith(f"{key}: ") for key in overrides) or (
        body.split(":")[0] in KEYS and any(str(key) in body for key in overrides)
    ), lines[0]


def check_steady_file(path, overrides: dict) -> None:
    """An accepted scene's steady file: it holds the values set, finite fields on the scene's cells, and the
    constants of its own scene by hand: theta_c = (1 - r) u / (r delta(u)), the regime from the sign of
    (1 - r)^2 - 4 r Gamma and xi_+ = -delta(u) / Re(lambda_+), lambda_+ = r Gamma / (m - q) (Vieta: no cancellation
    at tiny Gamma) or m, m = (r - 1) / 2, q^2 = m^2 - r Gamma (docs/model.md)."""
    import numpy as np
    import xarray as xr

    from heapflow import scene_of

    with xr.open_dataset(path) as ds:
        ds = ds.load()
    scene = scene_of(ds)
    for key, value in overrides.items():
        if isinstance(value, float) and math.isfinite(value):
            assert scene.get(key) == value, key
    assert set(scene.output.variables) <= set(ds.data_vars)
    for name in scene.output.variables:
        assert ds[name].sizes["x"] == scene.numerics.nx and np.all(np.isfinite(ds[name].values)), name
    mat = scene.material
    r, gamma = mat.restitution, mat.gamma
    delta_u = mat.jump_length + (mat.jump_growth * max(mat.trap_energy, 0.0) if mat.jump_law == "energy" else 0.0)
    m, disc = (r - 1) / 2, ((1 - r) ** 2 - 4 * r * gamma) / 4
    # the same products and quotients in another order: at most a few ulps (measured: equal); bound 2e-15
    assert float(ds["theta_c"]) == pytest.approx((1 - r) * mat.trap_energy / (r * delta_u), rel=2e-15)
    if abs(disc) > 1e-9 * m * m:
        assert ds.attrs["regime"] == ("real" if disc > 0 else "complex")
        lam_plus = r * gamma / (m - math.sqrt(disc)) if disc > 0 else m
        # q = sqrt(disc) carries disc's rounding, eps m^2 / (2 disc) <= 1.1e-7 relative at disc = 1e-9 m^2, which
        # moves m - q by (q / |m|) 1.1e-7 <= 3.5e-12 of it: 1e-11 bounds both computations' share
        assert float(ds["xi_plus"]) == pytest.approx(-delta_u / lam_plus, rel=1e-11)


LEAD_TOML = (
    __import__("pathlib").Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "lead-beads.toml"
).read_text()


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(cut=st.integers(0, len(LEAD_TOML)), insert=st.text(max_size=20), drop=st.integers(0, 40))
def test_malformed_scene_files_are_refused_in_one_line(tmp_path_factory, cut: int, insert: str, drop: int) -> None:
    """Splice random text into a good scene file: it loads, or it is refused with one line.  What loads is what the
    file says, read by Python's own TOML parser: every key it holds has its value in the scene, and a splice that
    leaves the TOML's contents as they were (a comment, blank space) is the built-in lead-beads scene."""
    import tomllib

    text = LEAD_TOML[:cut] + insert + LEAD_TOML[cut + drop :]
    path = tmp_path_factory.mktemp("fuzz") / "scene.toml"
    path.write_text(text, encoding="utf-8")
    try:
        scene = load_scene(path)
    except SceneError as exc:
        assert "\n" not in str(exc)
        return
    # a file heapflow reads is TOML (else this raises, and the test fails), read as a text file is (universal
    # newlines: a lone \r is a line break)
    parsed = tomllib.loads(path.read_text(encoding="utf-8"))
    for name, value in parsed.items():
        entries = value.items() if isinstance(value, dict) else [(None, value)]
        for key, item in entries:
            full = name if key is None else f"{name}.{key}"
            got = scene.get(full)
            assert (list(got) if isinstance(got, tuple) else got) == item, (full, item)  # a list is kept as a tuple
    if parsed == tomllib.loads(LEAD_TOML):
        assert scene.to_toml() == load_scene("lead-beads").to_toml()

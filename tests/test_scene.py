"""Scenes: built-ins, overrides, immutability, TOML round trip and every class of bad input."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from heapflow import SceneError, builtin_scenes, load_scene
from heapflow.scene import (
    SCHEMA,
    SECTIONS,
    SOLVERS,
    TOP_LEVEL,
    KeySpec,
    Scene,
    check_value,
    key_spec,
    parse_override,
    parse_value,
    scene_from_toml,
)
from heapflow.scene.schema import METADATA_KEY


def test_builtin_scenes_load_and_match_the_paper() -> None:
    assert set(builtin_scenes()) >= {"lead-beads", "glass-beads"}
    for name in builtin_scenes():
        scene = load_scene(name)
        assert scene.name == name and scene.title
    lead = load_scene("lead-beads")
    m = lead.material
    theta_c = (1 - m.restitution) * m.trap_energy / (m.restitution * m.jump_length)
    assert theta_c == pytest.approx(0.54, abs=0.005)  # the paper's Fig. 1
    assert lead.source.position == "center" and lead.cell.width == 0.2
    glass = load_scene("glass-beads")
    assert glass.source.position == "side" and glass.source.funnel == "tracking"
    assert glass.material.jump_length == pytest.approx(0.025e-2)
    # W = 0.32 g/s / (2500 kg/m3 * 5 mm * 0.6) as the scene file states
    assert glass.source.flux == pytest.approx(0.32e-3 / (2500 * 5e-3 * 0.6), rel=1e-4)


def test_overrides_give_a_new_scene() -> None:
    base = load_scene("lead-beads")
    other = load_scene("lead-beads", overrides={"material.restitution": 0.6, "numerics.nx": 50})
    assert other.material.restitution == 0.6 and other.numerics.nx == 50
    assert base.material.restitution == 0.5
    again = base.with_overrides({"source.position": "side"})
    assert again.source.position == "side" and base.source.position == "center"


def test_scenes_are_immutable() -> None:
    scene = load_scene("lead-beads")
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.material.restitution = 0.7  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.name = "x"  # type: ignore[misc]
    assert isinstance(scene.output.variables, tuple)


def test_every_key_is_declared_with_units_and_description() -> None:
    for section, specs in SCHEMA.items():
        for key, spec in specs.items():
            assert spec.description and spec.allowed, f"{section}.{key}"
            assert spec.kind in {"float", "int", "str", "list[str]"}


def test_every_field_carries_units_description_and_allowed_values() -> None:
    """Landlab style: walk the fields of every section class (and the Scene's top-level keys); each
    carries its metadata, numbers a unit, and SCHEMA is exactly what the fields declare."""
    classes = {**SECTIONS, "": Scene}
    for section, cls in classes.items():
        keys = SCHEMA[section] if section else TOP_LEVEL
        declared = [f for f in dataclasses.fields(cls) if METADATA_KEY in f.metadata]
        assert [f.name for f in declared] == list(keys), section
        for f in declared:
            info, spec = f.metadata[METADATA_KEY], keys[f.name]
            assert info.description and spec.allowed and spec.description == info.description, f"{section}.{f.name}"
            assert isinstance(info.units, str) and spec.units == info.units
            if spec.kind in ("float", "int"):
                assert spec.units, f"{section}.{f.name} is a number without a unit"
            default = None if f.default is dataclasses.MISSING else f.default
            assert spec.default == default
    assert [f.name for f in dataclasses.fields(Scene)] == ["name", *TOP_LEVEL, *SECTIONS]


def test_solver_names_are_one_list() -> None:
    """The scene's solver names (with their descriptions) are the choices of numerics.solver and the keys
    of the pde engine's factories."""
    from heapflow.engines.pde.solvers import SOLVER_FACTORIES

    assert set(SOLVER_FACTORIES) == set(SOLVERS)
    assert all(SOLVERS.values())
    assert SCHEMA["numerics"]["solver"].allowed == "one of " + ", ".join(f'"{name}"' for name in SOLVERS)


def test_key_spec_and_value_check_are_the_loaders() -> None:
    assert key_spec("material.restitution") is SCHEMA["material"]["restitution"]
    assert key_spec("engine") is TOP_LEVEL["engine"] and isinstance(key_spec("engine"), KeySpec)
    with pytest.raises(SceneError, match=r"^materal.gamma: unknown section; allowed: material, source"):
        key_spec("materal.gamma")
    with pytest.raises(SceneError, match=r"^numerics: a key to vary"):
        key_spec("numerics", undotted="a key to vary must be dotted")
    assert check_value("numerics.nx", key_spec("numerics.nx"), 64.0) == 64
    assert check_value("output.variables", key_spec("output.variables"), ["slope"]) == ("slope",)
    with pytest.raises(SceneError, match=r"^source.position: got 'middle'; allowed: one of \"center\", \"side\"$"):
        check_value("source.position", key_spec("source.position"), "middle")
    assert parse_value(" 0.5 ") == 0.5 and parse_value("side") == "side" and parse_value('"1"') == "1"


def test_toml_round_trip_of_builtins(tmp_path: Path) -> None:
    for name in builtin_scenes():
        scene = load_scene(name)
        path = tmp_path / f"{name}.toml"
        path.write_text(scene.to_toml())
        back = load_scene(path)
        assert dataclasses.replace(back, name=name) == scene


@settings(max_examples=100, deadline=None)
@given(
    r=st.floats(1e-6, 1 - 1e-9),
    u=st.floats(1e-9, 1.0),
    z0=st.floats(0.0, 10.0),
    nx=st.integers(2, 10**6).map(lambda n: 2 * n),  # a centre pour needs an even nx
    title=st.text(max_size=40),
)
def test_toml_round_trip_property(r: float, u: float, z0: float, nx: int, title: str) -> None:
    scene = load_scene(
        "lead-beads",
        {
            "material.restitution": r,
            "material.trap_energy": u,
            "source.drop_height": z0,
            "numerics.nx": nx,
            "title": title,
        },
    )
    assert scene_from_toml(scene.to_toml(), scene.name) == scene


def test_integral_float_accepted_for_int_and_int_for_float() -> None:
    scene = load_scene("lead-beads", {"numerics.nx": 64.0, "cell.width": 1})
    assert scene.numerics.nx == 64 and isinstance(scene.numerics.nx, int)
    assert scene.cell.width == 1.0 and isinstance(scene.cell.width, float)


BAD_OVERRIDES = [
    # wrong type
    ("material.restitution", "high", "a number with 0 < r < 1"),
    ("material.restitution", True, "a number"),
    ("numerics.nx", 3.5, "an integer with 3 <= nx"),
    ("numerics.nx", "100", "an integer with 3 <= nx"),
    ("output.variables", "height", "a non-empty list"),
    ("output.variables", ["height", 3], "a non-empty list"),
    ("source.position", 1, 'one of "center", "side"'),
    # out of range
    ("material.restitution", 1.0, "0 < r < 1"),
    ("material.restitution", 1.5, "0 < r < 1"),
    ("material.restitution", 0.0, "0 < r < 1"),
    ("material.gamma", 0.0, "> 0"),
    ("material.gamma", -1.0, "> 0"),
    ("material.trap_energy", -1e-3, "> 0"),
    ("material.jump_length", -2e-3, "> 0"),
    ("source.drop_height", -0.01, ">= 0"),
    ("source.flux", 0.0, "> 0"),
    ("source.radius", -0.001, ">= 0"),
    ("cell.width", -0.2, "> 0"),
    ("numerics.nx", 2, "an integer with 3 <= nx"),
    ("numerics.nx", 10**9, "an integer with 3 <= nx <= 10**8"),
    ("automaton.grains", 10**16, "1 <= grains <= 10**15"),
    ("numerics.t_end", 0.0, "> 0"),
    ("numerics.rtol", 1.0, "0 < rtol < 1"),
    ("output.interval", -1.0, "> 0"),
    ("output.variables", [], "a non-empty list"),
    ("output.variables", ["height", "height"], "without repeats"),
    ("output.variables", ["hieght"], '"height", "energy", "slope"'),
    # non-finite
    ("material.gamma", math.inf, "a number"),
    ("source.drop_height", math.nan, "a number"),
    ("cell.width", -math.inf, "a number"),
    # unknown choices
    ("source.position", "middle", 'one of "center", "side"'),
    ("source.funnel", "moving", 'one of "tracking", "fixed"'),
    ("cell.boundary", "periodic", 'one of "walls", "open"'),
    ("numerics.solver", "magic", 'one of "auto"'),
    ("material.jump_law", "linear", 'one of "constant", "energy"'),
    ("material.jump_growth", -0.1, ">= 0"),
    # consistency
    ("source.radius", 0.1, "smaller than half the cell width"),
    ("material.jump_growth", 0.5, 'must be 0 with material.jump_law = "constant"'),
]


def test_energy_jumps_need_the_pde_engine() -> None:
    with pytest.raises(SceneError, match=r'^material.jump_law: .*needs material.jump_law = "constant"$'):
        load_scene("lead-beads", {"engine": "automaton", "material.jump_law": "energy"})
    scene = load_scene("lead-beads", {"material.jump_law": "energy", "material.jump_growth": 0.5})
    assert scene.material.jump_growth == 0.5 and load_scene("lead-beads").material.jump_law == "constant"


@pytest.mark.parametrize(("key", "value", "allowed"), BAD_OVERRIDES)
def test_bad_values_refused_with_one_line_naming_the_key(key: str, value: object, allowed: str) -> None:
    with pytest.raises(SceneError) as info:
        load_scene("lead-beads", {key: value})
    message = str(info.value)
    assert message.startswith(f"{key}: ")
    assert allowed in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("key", "fragment"),
    [
        ("material.restitutoin", "allowed keys in [material]: restitution"),
        ("materal.restitution", "unknown section"),
        ("numerics", "must be dotted"),
    ],
)
def test_unknown_override_keys_refused(key: str, fragment: str) -> None:
    with pytest.raises(SceneError, match=None) as info:
        load_scene("lead-beads", {key: 1.0})
    assert str(info.value).startswith(key) and fragment in str(info.value)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


LEAD_TOML = (Path(__file__).parents[1] / "heapflow" / "scene" / "builtin" / "lead-beads.toml").read_text()


@pytest.mark.parametrize(
    ("edit", "key", "fragment"),
    [
        (lambda t: t.replace("gamma = 0.1", "gama = 0.1"), "material.gama", "unknown key"),
        (lambda t: t.replace("[material]", "[materials]"), "materials", "unknown key or section"),
        (lambda t: "colour = 'red'\n" + t, "colour", "unknown key or section"),
        (lambda t: t.replace("gamma = 0.1", "gamma = nan"), "material.gamma", "a number > 0"),
        (lambda t: t.replace("gamma = 0.1", "gamma = inf"), "material.gamma", "a number > 0"),
        (lambda t: t.replace("gamma = 0.1\n", ""), "material.gamma", "missing; required"),
        (lambda t: t.replace("nx = 200", "nx = 2"), "numerics.nx", "an integer with 3 <= nx"),
        (lambda t: t.replace("restitution = 0.5", "restitution = 1"), "material.restitution", "0 < r < 1"),
    ],
)
def test_bad_files_refused(tmp_path: Path, edit, key: str, fragment: str) -> None:
    path = _write(tmp_path, edit(LEAD_TOML))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    message = str(info.value)
    assert message.startswith(f"{key}: ") and fragment in message and "\n" not in message


def test_section_that_is_not_a_table(tmp_path: Path) -> None:
    text = (
        LEAD_TOML.replace("[output]\n", "")
        .replace("interval = 10.0\n", "")
        .replace('variables = ["height", "energy", "slope"]\n', "")
    )
    path = _write(tmp_path, "output = 3\n" + text)
    with pytest.raises(SceneError, match=r"^output: got 3; must be a table"):
        load_scene(path)


def test_malformed_toml(tmp_path: Path) -> None:
    path = _write(tmp_path, "[material\nrestitution = 0.5\n")
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert "malformed TOML" in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_unknown_scene_name_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="no built-in scene of that name; built-in scenes: glass-beads, lead-beads"):
        load_scene("copper-beads")
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "nothing.toml")
    with pytest.raises(SceneError, match="not found"):
        load_scene(str(tmp_path / "nothing.toml"))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("material.restitution=0.6", ("material.restitution", 0.6)),
        ("numerics.nx=400", ("numerics.nx", 400)),
        ("source.position=side", ("source.position", "side")),
        ('source.position="side"', ("source.position", "side")),
        ('output.variables=["height"]', ("output.variables", ["height"])),
        (" cell.width = 0.3 ", ("cell.width", 0.3)),
    ],
)
def test_parse_override(text: str, expected: tuple[str, object]) -> None:
    assert parse_override(text) == expected


def test_parse_override_needs_an_equals_sign() -> None:
    with pytest.raises(SceneError, match="KEY=VALUE"):
        parse_override("material.restitution")


# --------------------------------------------------------------------------
# list-valued keys in the comma form (--set output.variables=height,energy)
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("output.variables=height,energy", ["height", "energy"]),
        ("output.variables=height", ["height"]),
        ("output.variables= height , slope ", ["height", "slope"]),
        ('output.variables="height","energy"', ["height", "energy"]),
        ('output.variables=["height", "energy"]', ["height", "energy"]),
    ],
)
def test_every_list_valued_key_takes_the_comma_form(text: str, expected: list[str]) -> None:
    key, value = parse_override(text)
    assert (key, value) == ("output.variables", expected)
    assert load_scene("lead-beads", {key: value}).output.variables == tuple(expected)
    list_keys = [f"{s}.{k}" for s, specs in SCHEMA.items() for k, spec in specs.items() if spec.kind == "list[str]"]
    assert list_keys == ["output.variables"]  # every list-valued key: the comma form is the kind's, not the key's
    # a value that is not a list stays what it was for every other key (the sweep's --vary reads these)
    assert parse_value("height,energy") == "height,energy" and parse_value("0.5") == 0.5


def test_a_refused_list_shows_both_forms() -> None:
    with pytest.raises(SceneError) as info:
        load_scene("lead-beads", {"output.variables": list(parse_override("output.variables=height,heat")[1])})
    message = str(info.value)
    assert message.startswith("output.variables: got ['height', 'heat']; allowed: a non-empty list without repeats")
    assert '["height", "energy"]' in message and "height,energy in --set" in message
    with pytest.raises(SceneError, match="got 'height'"):  # a bare string in a file or from Python is no list
        load_scene("lead-beads", {"output.variables": "height"})


def test_parse_override_refuses_an_unknown_key() -> None:
    with pytest.raises(SceneError, match=r"^output.variable: unknown key; allowed keys in \[output\]"):
        parse_override("output.variable=height")


# --------------------------------------------------------------------------
# base: a scene file that starts from another scene
# --------------------------------------------------------------------------


def test_a_scene_file_starts_from_a_builtin_and_stores_the_complete_scene(tmp_path: Path) -> None:
    path = _write(tmp_path, 'base = "lead-beads"\ntitle = "mine"\n[material]\nrestitution = 0.6\n')
    scene = load_scene(path)
    lead = load_scene("lead-beads")
    assert scene.name == str(path) and scene.title == "mine"
    assert scene.material.restitution == 0.6 and scene.material.gamma == lead.material.gamma
    assert scene.numerics == lead.numerics and scene.description == lead.description
    stored = scene.to_toml()
    assert (
        "base" not in stored.split("[")[0]
        and stored == lead.with_overrides({"material.restitution": 0.6, "title": "mine"}).to_toml()
    )
    assert scene_from_toml(stored) == dataclasses.replace(scene, name="<string>")
    # overrides come last, over the base and the file
    assert load_scene(path, {"material.restitution": 0.7}).material.restitution == 0.7


def test_a_base_is_a_path_relative_to_the_file_and_bases_chain(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.toml").write_text('base = "glass-beads"\n[numerics]\nnx = 60\n')
    (tmp_path / "sub" / "b.toml").write_text('base = "../a.toml"\n[source]\ndrop_height = 0.02\n')
    scene = load_scene(tmp_path / "sub" / "b.toml")
    glass = load_scene("glass-beads")
    assert scene.numerics.nx == 60 and scene.source.drop_height == 0.02
    assert scene.source.position == glass.source.position and scene.material == glass.material


@pytest.mark.parametrize(
    ("files", "fragment"),
    [
        ({"a.toml": 'base = "a.toml"\n'}, "closes a cycle (a.toml -> a.toml)"),
        (
            {"a.toml": 'base = "b.toml"\n', "b.toml": 'base = "./a.toml"\n'},
            "closes a cycle (a.toml -> b.toml -> a.toml)",
        ),
        ({"a.toml": "base = 3\n"}, "base: got 3; allowed: a built-in scene name (glass-beads, lead-beads)"),
        ({"a.toml": 'base = "copper-beads"\n'}, "scene 'copper-beads': no built-in scene of that name"),
        ({"a.toml": 'base = "gone.toml"\n'}, "not found"),
        ({"a.toml": 'base = "lead-beads"\n[material]\ngama = 0.1\n'}, "material.gama: unknown key"),
        ({"a.toml": 'base = "lead-beads"\n[material]\nrestitution = 2.0\n'}, "material.restitution: got 2.0"),
        ({"a.toml": 'base = "b.toml"\n', "b.toml": "[material\n"}, "malformed TOML"),
    ],
)
def test_bad_bases_refused_in_one_line(tmp_path: Path, files: dict[str, str], fragment: str) -> None:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(tmp_path / "a.toml")
    message = str(info.value).replace(str(tmp_path) + "/", "")
    assert fragment in message and "\n" not in message, message


def test_base_is_only_a_file_key() -> None:
    with pytest.raises(SceneError, match="must be dotted"):
        load_scene("lead-beads", {"base": "glass-beads"})
    assert "base" not in TOP_LEVEL and "base" not in load_scene("lead-beads").to_dict()


def test_scene_text_is_the_builtin_file_as_written() -> None:
    from heapflow.scene import scene_text

    assert scene_text("lead-beads") == LEAD_TOML
    assert scene_from_toml(scene_text("glass-beads")).to_toml() == load_scene("glass-beads").to_toml()

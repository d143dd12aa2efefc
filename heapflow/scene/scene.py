"""Scenes: everything one run needs, read from TOML and validated on load.

A scene is a TOML file with the sections ``[material]``, ``[source]``, ``[cell]``,
``[numerics]`` and ``[output]`` (plus the optional top-level strings ``title`` and
``description``).  SI units throughout (m, s); energies per unit weight are
heights in m, as in the paper after dividing by ``m g``.  A file may start from another
scene with the top-level ``base = "lead-beads"`` (a built-in name, or a path relative to
the file) and set only what it changes; the loaded scene is complete, without ``base``.

Built-in scenes ship in ``heapflow/scene/builtin/*.toml`` and are named by their file
stem.  Every key is declared once, as a typed field of its section's dataclass
(:mod:`heapflow.scene.sections`; the top-level strings are fields of :class:`Scene`)
whose metadata carries its unit, description and allowed values; :data:`SCHEMA`
and :data:`TOP_LEVEL` are derived from those fields.  Unknown keys are errors, so
that a typo never passes silently, in a file or (for mypy) in the code.

>>> scene = load_scene("lead-beads", overrides={"material.restitution": 0.6})
>>> scene.material.restitution
0.6
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from .schema import KeySpec, SceneError, Unreadable, check_value, choice, is_control, key_specs, shown, text
from .sections import JUMP_LAWS, Automaton, Cell, Dynamics, Engine, Material, Numerics, Output, Source

__all__ = [
    "BASE",
    "SCHEMA",
    "SECTIONS",
    "TOP_LEVEL",
    "KeySpec",
    "Scene",
    "SceneError",
    "builtin_scenes",
    "check_value",
    "key_spec",
    "load_scene",
    "parse_override",
    "parse_value",
    "scene_from_toml",
    "scene_text",
]


# --------------------------------------------------------------------------
# the Scene: immutable, typed sections
# --------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Scene:
    """A validated, immutable scene.

    Sections are attributes typed with their dataclasses (``scene.material.restitution``
    is a float; a misspelt attribute is a mypy error); ``name`` is the built-in name or
    the file path the scene came from.  Use :meth:`with_overrides` (or :func:`load_scene`
    with ``overrides``) to get a changed copy.
    """

    name: str
    title: str = field(default="", metadata=text("one-line title of the scene"))
    engine: Engine = field(
        default="pde", metadata=choice("what computes a run: the continuum model (pde) or the lattice automaton")
    )
    description: str = field(default="", metadata=text("what the scene is and where its numbers come from"))
    material: Material
    source: Source
    cell: Cell
    dynamics: Dynamics
    numerics: Numerics
    automaton: Automaton
    output: Output = field(repr=False)

    def get(self, dotted: str) -> Any:
        """The value of a dotted key such as ``"material.restitution"``."""
        section, _, key = dotted.partition(".")
        if not key:
            return getattr(self, section)
        return getattr(getattr(self, section), key)

    def to_dict(self) -> dict[str, Any]:
        """The scene as nested plain data (what a TOML file would hold)."""
        out: dict[str, Any] = {key: getattr(self, key) for key in TOP_LEVEL}
        for section in SCHEMA:
            values = dataclasses.asdict(getattr(self, section))
            out[section] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in values.items()}
        return out

    def to_toml(self) -> str:
        """The complete scene as TOML text; ``load_scene`` of it gives this scene back."""
        lines = [f"{key} = {_toml_value(getattr(self, key))}" for key in TOP_LEVEL]
        for section in SCHEMA:
            lines.append("")
            lines.append(f"[{section}]")
            for key, value in dataclasses.asdict(getattr(self, section)).items():
                lines.append(f"{key} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"

    def with_overrides(self, overrides: Mapping[str, Any]) -> Scene:
        """A new scene with dotted keys replaced, validated like a file."""
        data = self.to_dict()
        _apply_overrides(data, overrides)
        return _build(data, self.name)


def _section_classes() -> dict[str, type]:
    hints = typing.get_type_hints(Scene)
    return {f.name: hints[f.name] for f in dataclasses.fields(Scene) if dataclasses.is_dataclass(hints[f.name])}


#: The section classes by section name, in file order: the fields of :class:`Scene` that are sections.
SECTIONS: dict[str, type] = _section_classes()

#: Every key of every section: its kind, unit, description, allowed values and default, read from
#: the fields of the section classes.
SCHEMA: dict[str, dict[str, KeySpec]] = {section: key_specs(cls) for section, cls in SECTIONS.items()}

#: Top-level keys: free text that travels with the scene, and the engine (fields of :class:`Scene`).
TOP_LEVEL: dict[str, KeySpec] = key_specs(Scene)


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def _toml_char(ch: str) -> str:
    if ch in _TOML_ESCAPES:
        return _TOML_ESCAPES[ch]
    if ch.isprintable():
        return ch
    return f"\\u{ord(ch):04x}" if ord(ch) <= 0xFFFF else f"\\U{ord(ch):08x}"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        escaped = "".join(_toml_char(ch) for ch in value)
        return f'"{escaped}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------


def _build(data: Mapping[str, Any], name: str) -> Scene:
    """Validate nested data into a Scene."""
    if not isinstance(data, Mapping):
        raise SceneError(name, "a scene must be a TOML table")
    for key in data:
        if key not in SCHEMA and key not in TOP_LEVEL:
            allowed = ", ".join([BASE, *TOP_LEVEL, *(f"[{s}]" for s in SCHEMA)])
            raise SceneError(key, f"unknown key or section; allowed at top level: {allowed}")
    top: dict[str, Any] = {}
    for key, spec in TOP_LEVEL.items():
        top[key] = check_value(key, spec, data.get(key, spec.default))
    sections: dict[str, Any] = {}
    for section, specs in SCHEMA.items():
        raw = data.get(section, {})
        if not isinstance(raw, Mapping):
            raise SceneError(section, f"got {raw!r}; must be a table [{section}]")
        for key in raw:
            if key not in specs:
                raise SceneError(f"{section}.{key}", f"unknown key; allowed keys in [{section}]: " + ", ".join(specs))
        values: dict[str, Any] = {}
        for key, spec in specs.items():
            dotted = f"{section}.{key}"
            if key in raw:
                values[key] = check_value(dotted, spec, raw[key])
            elif spec.required:
                raise SceneError(dotted, f"missing; required: {spec.description}, {spec.allowed}")
            else:
                values[key] = spec.default
        sections[section] = SECTIONS[section](**values)
    scene = Scene(name=name, **top, **sections)
    _check_consistency(scene)
    return scene


def _check_consistency(scene: Scene) -> None:
    """Checks that involve more than one key."""
    if scene.source.position == "center" and scene.numerics.nx % 2:
        raise SceneError(
            "numerics.nx",
            f"got {scene.numerics.nx}; must be even for a centre pour (the run computes one mirrored half)",
        )
    law, growth = scene.material.jump_law, scene.material.jump_growth
    if law == "constant" and growth != 0.0:
        raise SceneError(
            "material.jump_growth",
            f'got {growth!r}; must be 0 with material.jump_law = "constant" '
            f'(set material.jump_law = "energy" for {JUMP_LAWS["energy"]})',
        )
    if scene.engine == "automaton" and law != "constant":
        raise SceneError(
            "material.jump_law",
            f'got {law!r}; the automaton jumps one column at a time and needs material.jump_law = "constant"',
        )
    if scene.engine == "automaton":
        columns = scene.cell.width / scene.material.jump_length
        if abs(columns - round(columns)) > 1e-9 * columns or round(columns) < 2:
            raise SceneError(
                "cell.width",
                f"got {scene.cell.width!r}; the automaton needs a whole number (>= 2) of columns of width "
                f"material.jump_length = {scene.material.jump_length!r} m",
            )
    if scene.cell.width < MIN_JUMPS * scene.material.jump_length:
        raise SceneError(
            "cell.width",
            f"got {scene.cell.width!r}; must hold at least {MIN_JUMPS} jump lengths, >= {MIN_JUMPS} * "
            f"material.jump_length = {MIN_JUMPS * scene.material.jump_length!r} m (a grain jumps delta at each "
            "collision: a narrower cell has no room for a slope, and the model, made for many jumps across it, "
            "divides by zero)",
        )
    _check_tolerances(scene)
    snapshots = scene.numerics.t_end / scene.output.interval
    if scene.engine == "pde" and not snapshots <= MAX_SNAPSHOTS:
        raise SceneError(
            "output.interval",
            f"got {scene.output.interval!r}; numerics.t_end / output.interval = {snapshots:.3g} snapshots, "
            f"allowed: at most {MAX_SNAPSHOTS:.0e} (a larger output.interval, or a smaller numerics.t_end)",
        )
    reach = scene.cell.width / 2 if scene.source.position == "center" else scene.cell.width
    if scene.source.radius >= reach:
        where = "half the cell width" if scene.source.position == "center" else "the cell width"
        raise SceneError(
            "source.radius",
            f"got {scene.source.radius!r}; must be smaller than {where} "
            f"({reach!r} m) for a {scene.source.position} pour",
        )


#: Jump lengths (material.jump_length) a cell must hold at least: the automaton's two columns.
MIN_JUMPS = 2

#: Snapshots a run may be asked for at most (``numerics.t_end / output.interval``): far above what any
#: ``output.max_bytes`` lets a run write, but a count that a float and an int still hold exactly.
MAX_SNAPSHOTS = 1e15

#: Double precision's machine epsilon (``sys.float_info.epsilon``).
EPS = 2.220446049250313e-16

#: The smallest ``numerics.rtol``: 1000 eps.  A step's error estimate is the difference of two solutions,
#: each rounded to about eps times the tens to hundreds of operations of a step; below ~1000 eps the
#: estimate is rounding noise and no step size meets it (scipy itself raises an rtol below 100 eps).
RTOL_MIN = 1000 * EPS

#: The smallest ``numerics.atol`` (m): eps times a micron.  The heap starts flat at zero height, where the
#: error test divides by atol alone; a grain's height, a micron at the least for the grains a continuum
#: model describes, is rounded to eps x its size, so a smaller absolute error is below what any height holds.
ATOL_MIN = EPS * 1e-6


def _check_tolerances(scene: Scene) -> None:
    """Tolerances that double precision can meet (see :data:`RTOL_MIN` and :data:`ATOL_MIN`)."""
    rtol, atol = scene.numerics.rtol, scene.numerics.atol
    if rtol < RTOL_MIN:
        raise SceneError(
            "numerics.rtol",
            f"got {rtol!r}; allowed: a number with {RTOL_MIN:.3g} <= rtol < 1 (1000 x the double-precision "
            f"epsilon {EPS:.3g}: a step's error estimate is rounding noise below that)",
        )
    if atol < ATOL_MIN:
        raise SceneError(
            "numerics.atol",
            f"got {atol!r}; allowed: a number >= {ATOL_MIN:.3g} m (eps x 1 micron: a grain's height, a micron at "
            "the least, is rounded to that in double precision, so a smaller absolute error cannot be met)",
        )


# --------------------------------------------------------------------------
# overrides: the one parser of KEY=VALUE, used by --set and by the sweep's --vary
# --------------------------------------------------------------------------

#: What a key that is neither dotted nor a top-level key is told.
_UNDOTTED = "an override key must be dotted, e.g. material.restitution"


def key_spec(key: str, undotted: str = _UNDOTTED) -> KeySpec:
    """The declaration of a dotted key (``"material.restitution"``) or a top-level key (``"engine"``).

    Raises SceneError naming the key for an unknown section or key; ``undotted`` is the message
    for a key that is neither dotted nor top-level.
    """
    section, _, name = key.partition(".")
    if not name:
        if section in TOP_LEVEL:
            return TOP_LEVEL[section]
        raise SceneError(key, undotted)
    if section not in SCHEMA:
        raise SceneError(key, "unknown section; allowed: " + ", ".join(SCHEMA))
    if name not in SCHEMA[section]:
        raise SceneError(key, f"unknown key; allowed keys in [{section}]: " + ", ".join(SCHEMA[section]))
    return SCHEMA[section][name]


def _apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any]) -> None:
    for dotted, value in overrides.items():
        if not isinstance(dotted, str):
            raise SceneError(shown(dotted), "an override key must be a string, e.g. 'material.restitution'")
        key_spec(str(dotted))
        section, _, key = str(dotted).partition(".")
        if not key:
            data[section] = value
        else:
            data.setdefault(section, {})[key] = value


def parse_value(raw: str, spec: KeySpec | None = None) -> Any:
    """A command-line value: a TOML value (``0.6``, ``400``, ``"side"``, ``["height"]``), else a bare string.

    For a list-valued key (``spec.kind == "list[str]"``) a value that is not a TOML list is the comma
    form, ``height,energy`` (one item, ``height``, is a list of one), each item read like a value.
    The sweep's ``--vary`` reads its values without a spec: it varies no list.
    """
    raw = raw.strip()
    if any(is_control(ch) for ch in raw):
        return Unreadable(f"{shown(raw)}, a value with a control character (a newline?)")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        return Unreadable(f"a value nested too deep ({shown(raw)})")
    except ValueError:  # an integer of more digits than Python converts (sys.get_int_max_str_digits)
        return Unreadable(f"a number of {len(raw)} characters, beyond any number a scene holds")
    if spec is not None and spec.kind == "list[str]" and not isinstance(value, list):
        return [parse_value(item) for item in raw.split(",")]
    return value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a command-line ``KEY=VALUE``; VALUE is read by :func:`parse_value` for the key's kind
    (an unknown key is refused as by :func:`key_spec`)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SceneError(shown(text), "an override must look like KEY=VALUE, e.g. material.restitution=0.6")
    spec = key_spec(key)
    if any(is_control(ch) for ch in raw.strip()):
        raise SceneError(
            key,
            f"got {shown(raw)}, a value with a control character (a newline?); allowed: {spec.allowed}, "
            "on one line (give each key its own --set)",
        )
    return key, parse_value(raw, spec)


# --------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------


def builtin_scenes() -> dict[str, str]:
    """Built-in scene names mapped to their titles."""
    out = {}
    for entry in sorted(resources.files("heapflow.scene.builtin").iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[: -len(".toml")]] = str(data.get("title", ""))
    return out


def _is_builtin_name(name_or_path: str | Path) -> bool:
    """A string without a "/" and without ".toml" names a built-in scene; anything else is a path."""
    return isinstance(name_or_path, str) and "/" not in name_or_path and not name_or_path.endswith(".toml")


def _read_source(name_or_path: str | Path) -> tuple[str, str, str]:
    """Return (name, origin, text) of a built-in scene or a TOML file."""
    if not isinstance(name_or_path, (str, os.PathLike)) or not str(name_or_path).strip():
        raise SceneError(
            "scene",
            f"got {shown(name_or_path)}; allowed: a built-in scene name ({', '.join(builtin_scenes())}) "
            "or the path of a .toml file",
        )
    text_name = str(name_or_path)
    if _is_builtin_name(name_or_path):
        builtin = resources.files("heapflow.scene.builtin").joinpath(f"{text_name}.toml")
        if builtin.is_file():
            return text_name, f"built-in scene {text_name}", builtin.read_text(encoding="utf-8")
        there = _not_a_file(Path(text_name))
        raise SceneError(
            f"scene {shown(text_name)}",
            "no built-in scene of that name"
            + (f" (and ./{text_name} {there})" if there else "")
            + "; built-in scenes: "
            + ", ".join(builtin_scenes())
            + " (or give the path to a .toml file)",
        )
    path = Path(name_or_path)
    if not path.is_file():
        what = _not_a_file(path) or "not found"
        raise SceneError(
            f"scene file {shown(str(path))}", f"{what}; give a built-in scene name or an existing .toml file"
        )
    try:
        return str(path), f"scene file {str(path)!r}", path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}", f"cannot be read ({exc})") from None


def _not_a_file(path: Path) -> str:
    """What is at ``path`` when it is not a regular file ("is a directory", ...), "" when nothing is."""
    try:
        if path.is_dir():
            return "is a directory"
        if path.exists():
            return "is not a regular file (a FIFO, socket or device)"
    except OSError:  # a name too long, a folder without permission: as if nothing were there
        return ""
    return ""


def _parse_toml(text: str, origin: str) -> dict[str, Any]:
    """TOML text as data, or a one-line SceneError naming where it came from."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(origin, f"malformed TOML ({str(exc).splitlines()[0]})") from None
    except RecursionError:
        raise SceneError(
            origin, "lists or tables nested too deep; a scene value is a number, a string or a list of strings"
        ) from None
    except ValueError:  # an integer of more digits than Python converts (sys.get_int_max_str_digits)
        raise SceneError(origin, f"{_long_number(text)}; allowed: numbers within +-1.8e308 (a float's range)") from None


def _long_number(text: str) -> str:
    """Where the integer too long to read is: "an integer of N digits at line L"."""
    import re

    found = max(re.finditer(r"[0-9_]+", text), key=lambda m: m.end() - m.start(), default=None)
    if found is None:  # pragma: no cover - tomllib's ValueError is only this one
        return "a number too long to read"
    line = text.count("\n", 0, found.start()) + 1
    start = text.rfind("\n", 0, found.start()) + 1
    key, eq, _ = text[start : found.start()].partition("=")
    where = f" ({key.strip()})" if eq and key.strip() else ""
    return f"an integer of {found.end() - found.start()} digits at line {line}{where}"


def scene_text(name_or_path: str | Path) -> str:
    """The TOML text of a built-in scene (``heapflow scenes --show NAME``) or of a scene file, as written."""
    return _read_source(name_or_path)[2]


#: The top-level key of a scene file that names the scene it starts from.
BASE = "base"


def _identity(name: str, origin: str) -> str:
    """What makes two scene sources the same, for finding a cycle of bases."""
    return origin if origin.startswith("built-in") else str(Path(name).resolve())


def _merge(base: Mapping[str, Any], data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` over ``base``: a table replaces the base's keys one by one, any other value the whole entry."""
    out = dict(base)
    for key, value in data.items():
        below = out.get(key)
        out[key] = {**below, **value} if isinstance(value, Mapping) and isinstance(below, Mapping) else value
    return out


def _resolve_base(
    data: dict[str, Any], origin: str, folder: Path, chain: tuple[tuple[str, str], ...]
) -> dict[str, Any]:
    """The scene data with its ``base`` (and the base's base...) merged under it and the key removed.

    ``chain`` holds the (identity, name) of the scenes that led here, to refuse a cycle.
    """
    if BASE not in data:
        return data
    data = dict(data)
    base = data.pop(BASE)
    if not isinstance(base, str) or not base.strip():
        raise SceneError(
            f"{origin}: {BASE}",
            f"got {base!r}; allowed: a built-in scene name ({', '.join(builtin_scenes())}) "
            "or the path of a .toml file, relative to this file's folder",
        )
    target: str | Path = base if _is_builtin_name(base) else folder / base
    name, base_origin, text = _read_source(target)
    identity = _identity(name, base_origin)
    if any(identity == seen for seen, _ in chain):
        cycle = " -> ".join([shown for _, shown in chain] + [name])
        raise SceneError(f"{origin}: {BASE}", f"{base!r} closes a cycle ({cycle}); a scene cannot start from itself")
    below = _parse_toml(text, base_origin)
    below_folder = _builtin_folder() if base_origin.startswith("built-in") else Path(name).parent
    below = _resolve_base(below, base_origin, below_folder, (*chain, (identity, name)))
    return _merge(below, data)


def _builtin_folder() -> Path:
    return Path(str(resources.files("heapflow.scene.builtin")))


def _load_data(name_or_path: str | Path) -> tuple[str, dict[str, Any]]:
    """The name and the complete data of a scene: its TOML with every base merged under it."""
    name, origin, text = _read_source(name_or_path)
    data = _parse_toml(text, origin)
    folder = _builtin_folder() if origin.startswith("built-in") else Path(name).parent
    return name, _resolve_base(data, origin, folder, ((_identity(name, origin), name),))


def scene_from_toml(text: str, name: str = "<string>") -> Scene:
    """Validate TOML text into a Scene (as stored in an output file's ``scene`` attribute).

    A ``base`` in the text (never in a stored scene, which is complete) is resolved from the
    current folder.
    """
    data = _parse_toml(text, name)
    return _build(_resolve_base(data, name, Path("."), ()), name)


def load_scene(
    name_or_path: str | Path, overrides: Mapping[str, Any] | Iterable[tuple[str, Any]] | None = None
) -> Scene:
    """Load and validate a scene.

    Parameters
    ----------
    name_or_path:
        A built-in scene name (``heapflow scenes`` lists them) or a path to a TOML file.  A file
        may start from another scene, ``base = "lead-beads"`` (a built-in name, or a path relative
        to the file's folder), and set only the keys it changes; the Scene is the complete,
        resolved one (its :meth:`Scene.to_toml` has no ``base``).
    overrides:
        Dotted keys and values that replace the file's, e.g.
        ``{"material.restitution": 0.6}``; checked exactly like the file.

    Raises
    ------
    SceneError
        With a one-line message naming the key and what is allowed.
    """
    name, data = _load_data(name_or_path)
    if overrides:
        _apply_overrides(data, _override_items(overrides))
    return _build(data, name)


def _override_items(overrides: Any) -> dict[str, Any]:
    """``overrides`` (a mapping, or pairs of key and value) as a dict, or a SceneError saying what is allowed."""
    if isinstance(overrides, Mapping):
        return dict(overrides)
    try:
        return dict(overrides)
    except (TypeError, ValueError):
        raise SceneError(
            "overrides",
            f"got {shown(overrides)}; allowed: a mapping of dotted keys to values, "
            "e.g. {'material.restitution': 0.6}, or (key, value) pairs",
        ) from None

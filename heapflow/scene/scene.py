"""Scenes: everything one run needs, read from TOML and validated on load.

A scene is a TOML file with the sections ``[material]``, ``[source]``, ``[cell]``,
``[numerics]`` and ``[output]`` (plus the optional top-level strings ``title`` and
``description``).  SI units throughout (m, s); energies per unit weight are
heights in m, as in the paper after dividing by ``m g``.

Built-in scenes ship in ``heapflow/scene/builtin/*.toml`` and are named by their file
stem.  Every key is declared once in :data:`SCHEMA` with its type, its allowed
values, its unit and a description; unknown keys are errors, so that a typo
never passes silently.

>>> scene = load_scene("lead-beads", overrides={"material.restitution": 0.6})
>>> scene.material.restitution
0.6
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = [
    "SCHEMA",
    "KeySpec",
    "Scene",
    "SceneError",
    "builtin_scenes",
    "load_scene",
    "parse_override",
]


class SceneError(ValueError):
    """A scene value, key, name or file that heapflow refuses.

    The message is one line that names the offending key (or file) and says
    what is allowed.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


# --------------------------------------------------------------------------
# the schema: one KeySpec per key
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class KeySpec:
    """Declaration of one scene key.

    ``kind`` is one of ``"float"``, ``"int"``, ``"str"``, ``"list[str]"``;
    ``allowed`` says in words what values pass ``ok`` (it goes verbatim into
    the error message).
    """

    kind: str
    units: str
    description: str
    allowed: str
    ok: Callable[[Any], bool]
    default: Any = None  # None: the key is required

    @property
    def required(self) -> bool:
        return self.default is None


#: Fields that an output file can hold; ``output.variables`` selects among them.
OUTPUT_FIELDS = ("height", "energy", "slope", "critical_slope")

#: Time steppers ``numerics.solver`` may name: ``"auto"`` lets heapflow choose,
#: the others are py-pde's registered solver names.
SOLVERS = (
    "auto",
    "euler",
    "runge-kutta",
    "adams-bashforth",
    "implicit",
    "crank-nicolson",
    "scipy",
    "scipy-sparse",
    "persistent-bdf",
    "bdf2",
)


#: How the jump length depends on the grain's energy (``material.jump_law``).
JUMP_LAWS = ("constant", "energy")


def _choices(*names: str) -> str:
    return "one of " + ", ".join(f'"{c}"' for c in names)


def _num(units: str, allowed: str, ok: Callable[[Any], bool], description: str, **kw: Any) -> KeySpec:
    return KeySpec("float", units, description, f"a number {allowed}", ok, **kw)


def _str(description: str, *choices: str, default: str) -> KeySpec:
    return KeySpec("str", "", description, _choices(*choices), lambda v: v in choices, default=default)


SCHEMA: dict[str, dict[str, KeySpec]] = {
    "material": {
        "restitution": _num(
            "1", "with 0 < r < 1", lambda v: 0 < v < 1, "effective restitution coefficient r of a jump"
        ),
        "trap_energy": _num(
            "m", "> 0 (m)", lambda v: v > 0, "trapping energy per unit weight u below which a grain stops"
        ),
        "jump_length": _num("m", "> 0 (m)", lambda v: v > 0, "characteristic jump length delta of a flowing grain"),
        "gamma": _num(
            "1", "> 0", lambda v: v > 0, "phenomenological slope-relaxation coefficient Gamma of the closure"
        ),
        "jump_law": _str(
            "jump length of a grain: constant (delta = jump_length) or growing with its energy "
            "(delta = jump_length + jump_growth * e)",
            *JUMP_LAWS,
            default="constant",
        ),
        "jump_growth": _num(
            "1",
            ">= 0",
            lambda v: v >= 0,
            "beta in delta(e) = jump_length + beta e (e per unit weight, a length); 0 unless jump_law is energy",
            default=0.0,
        ),
    },
    "source": {
        "drop_height": _num(
            "m",
            ">= 0 (m)",
            lambda v: v >= 0,
            "fall height Z0 from the funnel to the heap top; impact energy per unit weight e0 = Z0",
        ),
        "flux": _num(
            "m2 s-1",
            "> 0 (m2 s-1)",
            lambda v: v > 0,
            "area flux W into the cell's cross-section: volume flux / (thickness * packing fraction)",
        ),
        "position": _str("where grains are poured", "center", "side", default="center"),
        "funnel": _str(
            "tracking: Z0 stays constant; fixed: Z0 falls as the heap rises", "tracking", "fixed", default="tracking"
        ),
        "radius": _num(
            "m", ">= 0 (m)", lambda v: v >= 0, "funnel radius over which the source is spread (0: a point)", default=0.0
        ),
    },
    "cell": {
        "width": _num("m", "> 0 (m)", lambda v: v > 0, "width of the Hele-Shaw cell"),
        "boundary": _str("walls: closed cell; open: grains leave at the edges", "walls", "open", default="walls"),
    },
    "dynamics": {
        "mobility": _num(
            "m2 s-1",
            "> 0 (m2 s-1)",
            lambda v: v > 0,
            "surface mobility D: flux per unit excess slope where the surface is supercritical",
            default=1e-2,
        ),
        "grain_speed": _num(
            "m s-1",
            "> 0 (m s-1)",
            lambda v: v > 0,
            "speed v of the flowing grains; energy and critical slope relax at the rate v / delta",
            default=0.5,
        ),
    },
    "numerics": {
        "nx": KeySpec(
            "int",
            "1",
            "number of grid cells across the cell",
            "an integer with 3 <= nx <= 10**8",
            lambda v: 3 <= v <= 10**8,
            default=200,
        ),
        "solver": _str("time stepper", *SOLVERS, default="auto"),
        "t_end": _num(
            "s", "> 0 (s)", lambda v: v > 0, "simulated time at which a run stops at the latest", default=2000.0
        ),
        "max_steps": KeySpec(
            "int",
            "1",
            "steps the default solver may take in a run before it stops with an error (a guard against a hang)",
            "an integer with 1 <= max_steps <= 10**9",
            lambda v: 1 <= v <= 10**9,
            default=2_000_000,
        ),
        "dt": _num(
            "s",
            ">= 0 (s)",
            lambda v: v >= 0,
            "time step of py-pde's explicit steppers (euler, adams-bashforth; the first step of runge-kutta);"
            " 0: half their estimated stability limit",
            default=0.0,
        ),
        "rtol": _num(
            "1", "with 0 < rtol < 1", lambda v: 0 < v < 1, "relative tolerance of adaptive steppers", default=1e-6
        ),
        "atol": _num("m", "> 0 (m)", lambda v: v > 0, "absolute tolerance of adaptive steppers", default=1e-9),
        "flux_smoothing": _num(
            "1",
            ">= 0",
            lambda v: v >= 0,
            "width of the C1 rounding of max(0, excess slope) in the flow law (0: plain max)",
            default=1e-4,
        ),
        "steady_tol": _num(
            "1",
            "with 0 < steady_tol < 1",
            lambda v: 0 < v < 1,
            "steady when dh/dt is uniform to this fraction of W / width",
            default=1e-6,
        ),
    },
    "automaton": {
        "grains": KeySpec(
            "int",
            "1",
            "grains poured in an automaton run",
            "an integer with 1 <= grains <= 10**15",
            lambda v: 1 <= v <= 10**15,
            default=100_000,
        ),
        "snapshot_every": KeySpec(
            "int",
            "1",
            "grains between two snapshots of an automaton run",
            "an integer with 1 <= snapshot_every <= 10**15",
            lambda v: 1 <= v <= 10**15,
            default=1000,
        ),
        "seed": KeySpec(
            "int",
            "1",
            "seed of the automaton's random generator (left/right choice, noise)",
            "an integer with 0 <= seed < 2**63",
            lambda v: 0 <= v < 2**63,
            default=0,
        ),
        "noise": _str(
            "randomness in the rules: none, a random trap threshold, or a random jump of 1 or 2 columns",
            "none",
            "threshold",
            "jump",
            default="none",
        ),
        "noise_amplitude": _num(
            "1",
            "with 0 <= amplitude < 1",
            lambda v: 0 <= v < 1,
            "threshold: u varies uniformly by +- amplitude * u; jump: probability of a double jump",
            default=0.0,
        ),
    },
    "output": {
        "interval": _num("s", "> 0 (s)", lambda v: v > 0, "simulated time between two snapshots", default=10.0),
        "max_bytes": _num(
            "bytes",
            "> 0 (bytes)",
            lambda v: v > 0,
            "largest output a job may write; larger ones are refused before they start",
            default=4e9,
        ),
        "variables": KeySpec(
            "list[str]",
            "",
            "fields written to the output file",
            "a non-empty list without repeats drawn from " + ", ".join(f'"{c}"' for c in OUTPUT_FIELDS),
            lambda v: bool(v) and len(set(v)) == len(v) and all(n in OUTPUT_FIELDS for n in v),
            default=["height", "energy", "slope"],
        ),
    },
}


def _any(value: Any) -> bool:
    return True


ENGINES = ("pde", "automaton")


#: Top-level keys: free text that travels with the scene.
TOP_LEVEL: dict[str, KeySpec] = {
    "title": KeySpec("str", "", "one-line title of the scene", "a string", _any, default=""),
    "engine": KeySpec(
        "str",
        "",
        "what computes a run: the continuum model (pde) or the lattice automaton",
        _choices(*ENGINES),
        lambda v: v in ENGINES,
        default="pde",
    ),
    "description": KeySpec(
        "str", "", "what the scene is and where its numbers come from", "a string", _any, default=""
    ),
}


# --------------------------------------------------------------------------
# the Scene: immutable sections
# --------------------------------------------------------------------------


def _section_class(section: str, specs: Mapping[str, KeySpec]) -> type:
    fields = [(key, Any) for key in specs]
    cls = dataclasses.make_dataclass(section.capitalize(), fields, frozen=True)
    cls.__doc__ = f"The [{section}] section of a scene: " + "; ".join(
        f"{k} ({s.units or '-'}): {s.description}" for k, s in specs.items()
    )
    return cls


_SECTION_CLASSES = {section: _section_class(section, specs) for section, specs in SCHEMA.items()}


@dataclass(frozen=True)
class Scene:
    """A validated, immutable scene.

    Sections are attributes (``scene.material.restitution``); ``name`` is the
    built-in name or the file path the scene came from.  Use
    :meth:`with_overrides` (or :func:`load_scene` with ``overrides``) to get a
    changed copy.
    """

    name: str
    title: str
    engine: str
    description: str
    material: Any
    source: Any
    cell: Any
    dynamics: Any
    numerics: Any
    automaton: Any
    output: Any = field(repr=False)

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


def _coerce(key: str, spec: KeySpec, value: Any) -> Any:
    """Type-check one value; return it in canonical form or raise SceneError."""
    refuse = SceneError(key, f"got {value!r}; allowed: {spec.allowed}")
    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise refuse
        value = float(value)
    elif spec.kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise refuse
    elif spec.kind == "str":
        if not isinstance(value, str):
            raise refuse
    elif spec.kind == "list[str]":
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise refuse
        value = tuple(value)
    else:  # pragma: no cover - schema error
        raise AssertionError(spec.kind)
    if not spec.ok(value):
        raise refuse
    return value


def _build(data: Mapping[str, Any], name: str) -> Scene:
    """Validate nested data into a Scene."""
    if not isinstance(data, Mapping):
        raise SceneError(name, "a scene must be a TOML table")
    for key in data:
        if key not in SCHEMA and key not in TOP_LEVEL:
            allowed = ", ".join([*TOP_LEVEL, *(f"[{s}]" for s in SCHEMA)])
            raise SceneError(key, f"unknown key or section; allowed at top level: {allowed}")
    top = {}
    for key, spec in TOP_LEVEL.items():
        top[key] = _coerce(key, spec, data.get(key, spec.default))
    sections = {}
    for section, specs in SCHEMA.items():
        raw = data.get(section, {})
        if not isinstance(raw, Mapping):
            raise SceneError(section, f"got {raw!r}; must be a table [{section}]")
        for key in raw:
            if key not in specs:
                raise SceneError(f"{section}.{key}", f"unknown key; allowed keys in [{section}]: " + ", ".join(specs))
        values = {}
        for key, spec in specs.items():
            dotted = f"{section}.{key}"
            if key in raw:
                values[key] = _coerce(dotted, spec, raw[key])
            elif spec.required:
                raise SceneError(dotted, f"missing; required: {spec.description}, {spec.allowed}")
            else:
                default = spec.default
                values[key] = tuple(default) if isinstance(default, list) else default
        sections[section] = _SECTION_CLASSES[section](**values)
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
            '(set material.jump_law = "energy" for delta = jump_length + jump_growth * e)',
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
    reach = scene.cell.width / 2 if scene.source.position == "center" else scene.cell.width
    if scene.source.radius >= reach:
        where = "half the cell width" if scene.source.position == "center" else "the cell width"
        raise SceneError(
            "source.radius",
            f"got {scene.source.radius!r}; must be smaller than {where} "
            f"({reach!r} m) for a {scene.source.position} pour",
        )


def _apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any]) -> None:
    for dotted, value in overrides.items():
        section, _, key = str(dotted).partition(".")
        if not key:
            if section in TOP_LEVEL:
                data[section] = value
                continue
            raise SceneError(str(dotted), "an override key must be dotted, e.g. material.restitution")
        if section not in SCHEMA:
            raise SceneError(str(dotted), "unknown section; allowed: " + ", ".join(SCHEMA))
        if key not in SCHEMA[section]:
            raise SceneError(str(dotted), f"unknown key; allowed keys in [{section}]: " + ", ".join(SCHEMA[section]))
        data.setdefault(section, {})[key] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a command-line ``KEY=VALUE``; VALUE is read as a TOML value, else as a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SceneError(text, "an override must look like KEY=VALUE, e.g. material.restitution=0.6")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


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


def _read_source(name_or_path: str | Path) -> tuple[str, str, str]:
    """Return (name, origin, text) of a built-in scene or a TOML file."""
    text_name = str(name_or_path)
    builtin = resources.files("heapflow.scene.builtin").joinpath(f"{text_name}.toml")
    if isinstance(name_or_path, str) and "/" not in text_name and not text_name.endswith(".toml"):
        if builtin.is_file():
            return text_name, f"built-in scene {text_name}", builtin.read_text(encoding="utf-8")
        raise SceneError(
            f"scene {text_name!r}",
            "no built-in scene of that name; built-in scenes: "
            + ", ".join(builtin_scenes())
            + " (or give the path to a .toml file)",
        )
    path = Path(name_or_path)
    if not path.is_file():
        raise SceneError(f"scene file {str(path)!r}", "not found; give a built-in scene name or an existing .toml file")
    try:
        return str(path), f"scene file {str(path)!r}", path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}", f"cannot be read ({exc})") from None


def _parse_toml(text: str, origin: str) -> dict[str, Any]:
    """TOML text as data, or a one-line SceneError naming where it came from."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(origin, f"malformed TOML ({str(exc).splitlines()[0]})") from None


def scene_from_toml(text: str, name: str = "<string>") -> Scene:
    """Validate TOML text into a Scene (as stored in an output file's ``scene`` attribute)."""
    data = _parse_toml(text, name)
    return _build(data, name)


def load_scene(
    name_or_path: str | Path, overrides: Mapping[str, Any] | Iterable[tuple[str, Any]] | None = None
) -> Scene:
    """Load and validate a scene.

    Parameters
    ----------
    name_or_path:
        A built-in scene name (``heapflow scenes`` lists them) or a path to a TOML file.
    overrides:
        Dotted keys and values that replace the file's, e.g.
        ``{"material.restitution": 0.6}``; checked exactly like the file.

    Raises
    ------
    SceneError
        With a one-line message naming the key and what is allowed.
    """
    name, origin, text = _read_source(name_or_path)
    data = _parse_toml(text, origin)
    if overrides:
        items = overrides.items() if isinstance(overrides, Mapping) else overrides
        _apply_overrides(data, dict(items))
    return _build(data, name)

"""What a scene key is: the metadata a section field carries, and the :class:`KeySpec` derived from it.

Every scene key is a field of a frozen dataclass (:mod:`heapflow.scene.sections`,
and the top-level strings of :class:`heapflow.scene.Scene`).  Its type annotation
says what kind of value it holds (``float``, ``int``, ``str``, a ``Literal`` of
the allowed choices, ``tuple[str, ...]``); its ``field(default=..., metadata=...)``,
the metadata made by :func:`number`, :func:`integer`, :func:`choice`, :func:`text`
or :func:`names`, carries the unit, the description, the allowed values in words
and the check.
:func:`key_specs` reads both into one :class:`KeySpec` per key, so a key is
declared exactly once.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

__all__ = [
    "METADATA_KEY",
    "KeyInfo",
    "KeySpec",
    "SceneError",
    "check_value",
    "choice",
    "choices_text",
    "field_spec",
    "integer",
    "key_specs",
    "names",
    "number",
    "quoted",
    "text",
]


class SceneError(ValueError):
    """A scene value, key, name or file that heapflow refuses.

    The message is one line that names the offending key (or file) and says
    what is allowed.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


#: The kinds of value a scene key holds, as :attr:`KeySpec.kind` names them.
Kind = Literal["float", "int", "str", "list[str]"]


@dataclass(frozen=True)
class KeySpec:
    """Declaration of one scene key, derived from its dataclass field (:func:`key_specs`).

    ``kind`` is one of ``"float"``, ``"int"``, ``"str"``, ``"list[str]"``;
    ``allowed`` says in words what values pass ``ok`` (it goes verbatim into
    the error message).
    """

    kind: Kind
    units: str
    description: str
    allowed: str
    ok: Callable[[Any], bool]
    default: Any = None  # None: the key is required

    @property
    def required(self) -> bool:
        return self.default is None


# --------------------------------------------------------------------------
# field metadata
# --------------------------------------------------------------------------

#: The key under which a field's ``metadata`` holds its :class:`KeyInfo`.
METADATA_KEY = "heapflow.scene"


@dataclass(frozen=True)
class KeyInfo:
    """What a scene field's metadata carries: unit (UDUNITS, ``"1"`` dimensionless, ``""`` for text),
    description, the allowed values in words and the check.  A choice leaves ``allowed`` and ``check``
    empty: both come from the ``Literal`` of its annotation."""

    units: str
    description: str
    allowed: str = ""
    check: Callable[[Any], bool] | None = None


#: A field's metadata: ``{METADATA_KEY: KeyInfo(...)}``, as ``dataclasses.field(metadata=...)`` takes it.
Metadata = Mapping[str, KeyInfo]


def number(units: str, allowed: str, check: Callable[[float], bool], description: str) -> Metadata:
    """Metadata of a ``float`` key: ``allowed`` completes "a number ..." (e.g. ``"> 0 (m)"``)."""
    return {METADATA_KEY: KeyInfo(units, description, f"a number {allowed}", check)}


def integer(allowed: str, check: Callable[[int], bool], description: str) -> Metadata:
    """Metadata of an ``int`` key (a count, dimensionless): ``allowed`` is the whole text, "an integer with ..."."""
    return {METADATA_KEY: KeyInfo("1", description, allowed, check)}


def choice(description: str) -> Metadata:
    """Metadata of a key typed ``Literal[...]``: its choices, their text in messages; the check, from the type."""
    return {METADATA_KEY: KeyInfo("", description)}


def _any(value: Any) -> bool:
    return True


def text(description: str) -> Metadata:
    """Metadata of a free-text ``str`` key."""
    return {METADATA_KEY: KeyInfo("", description, "a string", _any)}


def names(
    description: str, allowed: str, check: Callable[[tuple[str, ...]], bool], example: tuple[str, ...]
) -> Metadata:
    """Metadata of a ``tuple[str, ...]`` key (a TOML list of strings).

    The allowed text ends with both ways of writing ``example``: the TOML list of a file, and the
    comma form that ``--set KEY=a,b`` also takes (:func:`heapflow.scene.parse_value`).
    """
    toml = "[" + quoted(example) + "]"
    forms = f"{allowed}, written {toml} (or {','.join(example)} in --set)"
    return {METADATA_KEY: KeyInfo("", description, forms, check)}


def quoted(choices: tuple[str, ...]) -> str:
    """``"a", "b"``: names as the allowed text of a key lists them."""
    return ", ".join(f'"{c}"' for c in choices)


def choices_text(choices: tuple[str, ...]) -> str:
    """``one of "a", "b"``: the allowed text of a choice."""
    return "one of " + quoted(choices)


def _one_of(choices: tuple[str, ...]) -> Callable[[Any], bool]:
    return lambda value: value in choices


# --------------------------------------------------------------------------
# the KeySpec of each field
# --------------------------------------------------------------------------


def _kind(annotation: Any) -> tuple[Kind, tuple[str, ...]]:
    """The kind of value an annotation declares, and its choices (for a Literal)."""
    if annotation is float:
        return "float", ()
    if annotation is int:
        return "int", ()
    if annotation is str:
        return "str", ()
    if typing.get_origin(annotation) is Literal:
        return "str", tuple(typing.get_args(annotation))
    if typing.get_origin(annotation) is tuple and typing.get_args(annotation)[1:] == (Ellipsis,):
        return "list[str]", ()
    raise TypeError(f"a scene key cannot be of type {annotation!r}")


def field_spec(cls: type, f: dataclasses.Field[Any], annotation: Any) -> KeySpec:
    """The KeySpec of one field of a scene dataclass."""
    info = f.metadata[METADATA_KEY]
    kind, options = _kind(annotation)
    allowed, check = (choices_text(options), _one_of(options)) if options else (info.allowed, info.check)
    if check is None or not allowed:  # pragma: no cover - a declaration error
        raise TypeError(f"{cls.__name__}.{f.name}: a key needs an allowed text and a check, or a Literal type")
    default = None if f.default is dataclasses.MISSING else f.default
    return KeySpec(kind, info.units, info.description, allowed, check, default=default)


def key_specs(cls: type) -> dict[str, KeySpec]:
    """The KeySpec of every field of ``cls`` that carries scene metadata, in declaration order."""
    hints = typing.get_type_hints(cls)
    return {f.name: field_spec(cls, f, hints[f.name]) for f in dataclasses.fields(cls) if METADATA_KEY in f.metadata}


def check_value(key: str, spec: KeySpec, value: Any) -> Any:
    """Type-check one value of ``key``; return it in canonical form (float, int, str, tuple) or raise SceneError."""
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

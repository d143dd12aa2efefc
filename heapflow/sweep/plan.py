"""What a sweep runs: the ``--vary`` grammar, its checks against the scene schema, and the members."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..analysis.translating import refuse as refuse_translating
from ..engines import engine_class
from ..scene import (
    KeySpec,
    OutputSize,
    Scene,
    SceneError,
    check_resources,
    check_value,
    key_spec,
    parse_value,
)

#: The scalar results of a member (a run's; a steady member has the translation speed only, the rest NaN).
RESULTS = (
    "translation_speed",
    "steady_time",
    "translation_residual",
    "mass_balance_error",
    "deviation_from_analytic",
    "deviation_from_finite_mobility",
)

#: The further scalar results of a steady sweep's member (its translating state solved directly): how the
#: fixed point was found and the co-moving Jacobian's leading eigenvalue (NaN where the member has none).
STEADY_RESULTS = (
    "fixed_point_iterations",
    "fixed_point_residual",
    "leading_eigenvalue_real",
    "leading_eigenvalue_imag",
)

#: What a sweep computes for each member (the sweep file's ``sweep_model`` attribute).
SWEEP_MODELS = {False: "run", True: "translating state"}

#: The ``status`` flag of a member: its values and their meanings.
STATUS = {"pending": 0, "done": 1, "failed": 2}

#: Keys a sweep cannot vary (free text, or a list).
_NOT_VARIED = ("title", "description", "output.variables")


class SweepError(ValueError):
    """A sweep that cannot start: bad workers or scheduler, or an unreachable cluster."""


def result_names(steady: bool) -> tuple[str, ...]:
    """The scalar results a member of a run sweep (``steady`` False) or a steady sweep keeps."""
    return RESULTS + STEADY_RESULTS if steady else RESULTS


def dimension_name(key: str) -> str:
    """The sweep dimension of a scene key: dots turned into underscores."""
    return key.replace(".", "_")


def vary_spec(key: str) -> KeySpec:
    """The declaration of a key a sweep may vary (the scene layer's, refusing the keys of ``_NOT_VARIED``)."""
    if key in _NOT_VARIED:
        raise SceneError(key, "cannot be varied in a sweep; vary a number or a choice of the scene instead")
    return key_spec(key, undotted="a key to vary must be dotted, e.g. source.drop_height (or engine)")


def _range(key: str, spec: KeySpec, text: str) -> list[Any]:
    """``start:stop:count``: count values from start to stop, both included."""
    parts = text.split(":")
    form = f"got {text!r}; a range is start:stop:count (count values, both ends included)"
    if len(parts) != 3:
        raise SceneError(key, form)
    bounds = [parse_value(p) for p in parts]
    start, stop, count = bounds
    numeric = all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in (start, stop))
    if not numeric or isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 10**6:
        raise SceneError(key, form + " with numbers start, stop and an integer count >= 1")
    values = [float(v) for v in np.linspace(float(start), float(stop), count)] if count > 1 else [float(start)]
    if spec.kind == "int":
        if not all(v.is_integer() for v in values):
            shown = ", ".join(f"{v:g}" for v in values[:4]) + (", ..." if count > 4 else "")
            raise SceneError(key, f"range {text} gives {shown}, not all integers; allowed: {spec.allowed}")
        return [int(v) for v in values]
    return values


def parse_vary(text: str) -> tuple[str, list[Any]]:
    """Parse a command-line ``KEY=v1,v2,...`` or ``KEY=start:stop:count`` into the key and its values.

    Each value is read like ``--set`` reads one (as TOML, else a bare string) and
    checked against the key's declaration; the range form is for numeric keys.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not raw.strip():
        raise SceneError(
            text, "--vary must look like KEY=v1,v2,... or KEY=start:stop:count, e.g. source.drop_height=0.01:0.14:14"
        )
    spec = vary_spec(key)
    raw = raw.strip()
    if spec.kind in ("float", "int") and ":" in raw and "," not in raw:
        return key, _range(key, spec, raw)
    return key, [parse_value(item) for item in raw.split(",")]


def check_vary(vary: Mapping[str, Sequence[Any]]) -> dict[str, list[Any]]:
    """Each key declared and variable, each value valid for its key, no value twice."""
    if not vary:
        raise SceneError("--vary", "nothing to vary; give at least one KEY=v1,v2,...")
    out: dict[str, list[Any]] = {}
    for key, values in vary.items():
        spec = vary_spec(str(key))
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence | np.ndarray) or len(values) == 0:
            raise SceneError(str(key), f"got {values!r}; give a non-empty list of values, each {spec.allowed}")
        checked = [check_value(str(key), spec, v.item() if isinstance(v, np.generic) else v) for v in values]
        if len(set(checked)) != len(checked):
            repeated = sorted({v for v in checked if checked.count(v) > 1}, key=str)
            raise SceneError(str(key), f"value {repeated[0]!r} given twice; each value of a varied key once")
        out[str(key)] = checked
    return out


#: Members a sweep may have: planning checks each member's scene (0.1 ms each), and even a steady sweep's
#: members take 45 ms each on a worker.
MAX_MEMBERS = 100_000


@dataclass(frozen=True)
class Member:
    """One member of a sweep: its position along the sweep dimensions and its scene."""

    index: tuple[int, ...]
    flat: int
    overrides: dict[str, Any]
    scene: Scene

    def label(self) -> str:
        return ", ".join(f"{dimension_name(k)}={v!r}" for k, v in self.overrides.items())


def plan(
    scene: Scene, vary: Mapping[str, Sequence[Any]], *, steady: bool = False
) -> tuple[dict[str, list[Any]], list[Member]]:
    """The checked values and every member of the sweep, each member's scene validated and its
    resources checked (as :func:`heapflow.run` will, or with ``steady`` as
    :func:`heapflow.translating_state` will: the PDE engine, a tracking funnel), so that a bad
    member is refused before any run."""
    values = check_vary(vary)
    keys = list(values)
    shape = tuple(len(values[k]) for k in keys)
    total = math.prod(shape)
    if total > MAX_MEMBERS:  # before the members are built: that alone takes 0.1 ms a member
        counts = " x ".join(str(n) for n in shape)
        raise SceneError(
            "--vary", f"{counts} = {total} members, more than {MAX_MEMBERS}; vary fewer values, or split the sweep"
        )
    members = []
    for flat, index in enumerate(np.ndindex(*shape)):
        overrides = {k: values[k][i] for k, i in zip(keys, index, strict=True)}
        member = scene.with_overrides(overrides)
        if steady:
            refuse_translating(member)
            check_resources(member, "steady", OutputSize(member.numerics.nx, 6, "numerics.nx", what="cells"))
        else:
            check_resources(member, "run", engine_class(member).output_size(member))
        members.append(Member(tuple(int(i) for i in index), flat, overrides, member))
    return values, members


#: Members of a chunk at least (where the chain along the last key has them): a few ms each, no worth cutting.
CHUNK_MIN = 3


def chains(todo: Sequence[Member], pieces: int) -> list[list[Member]]:
    """The members of a steady sweep in chunks, each solved in order by one task, every member started
    from the one before it: the chains along the last varied key (contiguous in the plan's flat order),
    each cut into contiguous parts of ``CHUNK_MIN`` members or more so that there are about ``pieces``
    chunks in all (more when there are more chains, fewer when there are few members)."""
    lines: list[list[Member]] = []
    for member in todo:
        if lines and lines[-1][-1].index[:-1] == member.index[:-1]:
            lines[-1].append(member)
        else:
            lines.append([member])
    if not lines:
        return []
    parts = max(1, -(-pieces // len(lines)))
    out: list[list[Member]] = []
    for line in lines:
        for part in np.array_split(np.arange(len(line)), min(parts, -(-len(line) // CHUNK_MIN))):
            out.append([line[int(i)] for i in part])
    return out

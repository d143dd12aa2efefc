"""Regression check: a fixed set of scenes must give the same numbers before and after a code change.

Meant for a restructuring of the package (modules moved, nothing recomputed differently): it
uses only the top-level API (``heapflow.load_scene``, ``run``, ``steady_profile``, ``sweep``,
``fit_profile``, ``scene_of``), never a submodule, so the same script runs on the old and the
new layout.  For each case of ``CASES`` it computes the Dataset and keeps

* every numeric variable, data and coordinate alike (fields over time, the steady shape,
  translation_speed, steady_time, mass_balance_error, deviation_from_analytic, the steady
  model's constants, the fits' parameters, ...), stored flat as ``<case>__<variable>`` with
  dimensions renamed ``<case>__<dim>`` so that every case fits in one file;
* the text variables (a sweep's per-member ``stop_reason`` and ``message``) and every
  attribute but those of ``EXCLUDED_ATTRS``: the results (``stop_reason``,
  ``steady_state_reached``, ``regime``, ``rhs_evaluations``, the automaton's counters, ...) and
  the descriptive text (``title``, ``solver``, ``model_processes``, ...), as global attributes
  ``<case>__text__<name>`` and ``<case>__attr__<name>``, compared as exact strings;
* the scene, compared as a Scene (``heapflow.scene_of``), not as TOML text.

Check mode compares the set of variables, their shapes and dtypes, every value (max absolute
and relative difference per variable, NaN where the reference has NaN), the text variables,
the attributes and the scenes, prints a table and exits 1 on any mismatch.  A variable the
reference has not got (a result added since, e.g. ``analytic_theta_c``), or an attribute of a
known case it has not got, is listed as "new in this version" and does not fail; every variable
and attribute of the reference must still be there and match exactly.  What is left out
because it is not reproducible (wall-clock times, time stamps, the installed version
string) is listed in ``EXCLUDED_VARIABLES`` and ``EXCLUDED_ATTRS``.

Run from the repository root, with the tree to test first on the path (check that the
``heapflow imported from`` line names it):

    PYTHONPATH=. python experiments/trajectory_check.py --write-reference   # on the old code
    PYTHONPATH=. python experiments/trajectory_check.py                     # on the new code

It takes about 7 s with numba's cache warm and 30 s cold (compilation, measured on 2 cores); the
reference is ``experiments/trajectory_reference.nc`` (``--reference PATH`` for another).

History of the reference: written by the code before the layered restructuring (f4a4477); every
case matched it bit for bit after the restructuring and after the workflow changes (30e4a37).  It
was written anew when the funnel's landing zone changed the physics of scenes with a funnel
radius (the glass-beads cases; every lead-beads and automaton case still matched the old
reference bit for bit, and its values are kept in the new one).  Written anew at 1c0f362
(2026-12-24): issue 13's changes to bdf2 (its error norm, Newton's stop, the Jacobian's rows
kept for the run) had moved every transient case's steps and last digits, deliberately, and
the slow test had failed on it since; the steady, fit and automaton cases were unchanged.
Write it anew only for a deliberate change of the numbers, and say so in the commit.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

import heapflow

DEFAULT_REFERENCE = Path(__file__).with_name("trajectory_reference.nc")

#: Round-off bound of the comparison: a variable passes when max |new - ref| <= RTOL * max |ref| + ATOL.
#: A restructuring that only moves code should give bit-identical numbers on the same machine
#: (same source, same compiler, same libraries); we allow a little round-off because numba
#: recompiles the kernels from their new modules, and different inlining or vectorisation may
#: reorder a floating-point reduction (1 ulp, ~1e-16 relative, per operation).  Accumulated over
#: the ~1e4 to 1e5 steps of a run such reorderings stay below ~1e-12; 1e-9 leaves room for that
#: and is still three orders below the solvers' rtol = 1e-6, so a change of the step sequence
#: (a step accepted or rejected differently, a changed formula) cannot pass.  ATOL only keeps
#: an all-zero variable from needing |new - ref| < 0.
RTOL = 1e-9
ATOL = 1e-300

#: Variables not compared: the members' wall-clock times differ from run to run.
EXCLUDED_VARIABLES = frozenset({"member_wall_time"})

#: Attributes not compared: the wall-clock time of a run, the creation time stamp (``history``),
#: the installed package's version (``source``, read from the installed metadata, not from the
#: tree under test), and the scene's TOML text (compared as a Scene, through heapflow.scene_of).
EXCLUDED_ATTRS = frozenset({"wall_time_seconds", "history", "source", "scene"})

SEP = "__"


@dataclass(frozen=True)
class Case:
    """One scene and what is computed from it.

    ``kind`` is ``"run"`` (heapflow.run), ``"steady"`` (heapflow.steady_profile) or ``"sweep"``
    (heapflow.sweep over ``vary``, one local worker).  With ``fit_exclude`` set, the case also
    records ``heapflow.fit_profile`` of its steady shape (a run's or sweep's ``steady_shape``,
    a steady profile's ``height``) as the extra case ``<name>_fit``.
    """

    name: str
    kind: str
    scene: str
    overrides: Mapping[str, Any]
    what: str
    vary: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    fit_exclude: float | None = None


CASES: tuple[Case, ...] = (
    # transient runs, PDE engine
    Case(
        "lead_run",
        "run",
        "lead-beads",
        {"numerics.nx": 100},
        "lead beads, default solver (bdf2), to the steady state",
        fit_exclude=0.005,
    ),
    Case(
        "glass_fixed_run",
        "run",
        "glass-beads",
        {"numerics.nx": 100, "source.funnel": "fixed", "numerics.t_end": 200.0},
        "glass beads, fixed funnel (tox -e cf's run): stops when the heap reaches the funnel",
    ),
    Case(
        "glass_run",
        "run",
        "glass-beads",
        {"numerics.nx": 100},
        "glass beads, side pour, radius 0.5 cm, tracking funnel, to the steady state",
    ),
    Case(
        "lead_energy_run",
        "run",
        "lead-beads",
        {"numerics.nx": 100, "material.jump_law": "energy", "material.jump_growth": 0.1},
        "lead beads with energy-dependent jumps (transient model)",
    ),
    Case(
        "lead_persistent_bdf_run",
        "run",
        "lead-beads",
        {"numerics.nx": 40, "numerics.solver": "persistent-bdf"},
        "lead beads, scipy's BDF kept across interrupts",
    ),
    Case(
        "lead_scipy_sparse_run",
        "run",
        "lead-beads",
        {"numerics.nx": 40, "numerics.solver": "scipy-sparse"},
        "lead beads, py-pde's ScipySolver with the sparsity pattern",
    ),
    # the lattice automaton
    Case(
        "automaton_run",
        "run",
        "lead-beads",
        {"engine": "automaton", "automaton.grains": 20_000, "automaton.snapshot_every": 1000, "automaton.seed": 1},
        "lattice automaton on lead beads, deterministic rules",
    ),
    Case(
        "automaton_noise_run",
        "run",
        "lead-beads",
        {
            "engine": "automaton",
            "automaton.grains": 20_000,
            "automaton.snapshot_every": 1000,
            "automaton.seed": 7,
            "automaton.noise": "threshold",
            "automaton.noise_amplitude": 0.3,
        },
        "lattice automaton with random trap thresholds (the seeded generator)",
    ),
    # a sweep on dask.distributed
    Case(
        "lead_sweep",
        "sweep",
        "lead-beads",
        {"numerics.nx": 20},
        "sweep over source.drop_height, one local dask worker",
        vary={"source.drop_height": [0.02, 0.05]},
        fit_exclude=0.005,
    ),
    # steady profiles: closed form in the three eigenvalue regimes, and the numerical energy law
    Case(
        "lead_steady_real",
        "steady",
        "lead-beads",
        {},
        "closed form, real eigenvalues ((1-r)^2 = 0.25 > 4 r Gamma = 0.2)",
        fit_exclude=0.005,
    ),
    Case(
        "lead_steady_complex",
        "steady",
        "lead-beads",
        {"material.gamma": 1.0},
        "closed form, complex eigenvalues (4 r Gamma = 2 > 0.25)",
    ),
    Case(
        "lead_steady_degenerate",
        "steady",
        "lead-beads",
        # q^2 = ((r-1)/2)^2 - r Gamma = 0.0625 - 0.5 * 0.125 = 0 exactly in binary floating point
        {"material.gamma": 0.125},
        "closed form, repeated eigenvalue (q = 0, the series branch)",
    ),
    Case(
        "lead_steady_energy",
        "steady",
        "lead-beads",
        {"material.jump_law": "energy", "material.jump_growth": 0.1},
        "numerical steady profile with energy-dependent jumps (solve_ivp DOP853)",
    ),
    Case(
        "glass_steady",
        "steady",
        "glass-beads",
        {},
        "closed form, glass beads, side pour",
    ),
)


# --------------------------------------------------------------------------------------------
# computing the cases
# --------------------------------------------------------------------------------------------


def compute(case: Case) -> dict[str, xr.Dataset]:
    """The Datasets of one case: its own, and its fit when ``fit_exclude`` is set."""
    scene = heapflow.load_scene(case.scene, overrides=dict(case.overrides))
    if case.kind == "run":
        ds = heapflow.run(scene)
        shape = "steady_shape"
    elif case.kind == "steady":
        ds = heapflow.steady_profile(scene)
        shape = "height"
    elif case.kind == "sweep":
        ds = heapflow.sweep(scene, {k: list(v) for k, v in case.vary.items()}, None, workers=1, progress=False)
        shape = "steady_shape"
    else:
        raise ValueError(f"case {case.name}: unknown kind {case.kind!r}")
    out = {case.name: ds}
    if case.fit_exclude is not None:
        out[f"{case.name}_fit"] = heapflow.fit_profile(ds[shape], exclude=case.fit_exclude)
    return out


def compute_all() -> tuple[dict[str, xr.Dataset], dict[str, float]]:
    datasets: dict[str, xr.Dataset] = {}
    seconds: dict[str, float] = {}
    for case in CASES:
        started = time.perf_counter()
        datasets.update(compute(case))
        seconds[case.name] = time.perf_counter() - started
        print(f"  {case.name:26s} {seconds[case.name]:7.2f} s  {case.what}", flush=True)
    return datasets, seconds


# --------------------------------------------------------------------------------------------
# flattening every case into one Dataset, and back
# --------------------------------------------------------------------------------------------


def _is_numeric(values: np.ndarray) -> bool:
    return values.dtype.kind in "biuf"


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value.tolist() if hasattr(value, "tolist") else value)


def flatten(datasets: Mapping[str, xr.Dataset]) -> xr.Dataset:
    """One Dataset holding every case's numbers (``case__var``), text variables and attributes."""
    variables: dict[str, xr.Variable] = {}
    attrs: dict[str, str] = {}
    for case, ds in datasets.items():
        for name, var in ds.variables.items():
            if name in EXCLUDED_VARIABLES:
                continue
            values = var.values
            if _is_numeric(values):
                if values.dtype.kind == "b":  # netCDF has no booleans
                    values = values.astype(np.int8)
                dims = tuple(f"{case}{SEP}{d}" for d in var.dims)
                variables[f"{case}{SEP}{name}"] = xr.Variable(dims, values)
            else:
                attrs[f"{case}{SEP}text{SEP}{name}"] = json.dumps(np.asarray(values).astype(str).tolist())
        for key, value in ds.attrs.items():
            if key not in EXCLUDED_ATTRS:
                attrs[f"{case}{SEP}attr{SEP}{key}"] = _text(value)
        if "scene" in ds.attrs:
            attrs[f"{case}{SEP}scene"] = str(ds.attrs["scene"])
            attrs[f"{case}{SEP}scene_name"] = str(ds.attrs.get("scene_name", "<file>"))
    out = xr.Dataset(variables)
    out.attrs.update(attrs)
    return out


def provenance(seconds: Mapping[str, float]) -> dict[str, str]:
    return {
        "title": "heapflow trajectory reference (experiments/trajectory_check.py)",
        "created_by": f"heapflow {heapflow.__version__} imported from {Path(heapflow.__file__).parent}",
        "platform": f"{platform.platform()}; python {platform.python_version()}; numpy {np.__version__}",
        "cases": json.dumps(
            {
                c.name: {"kind": c.kind, "scene": c.scene, "overrides": dict(c.overrides), "vary": dict(c.vary)}
                for c in CASES
            }
        ),
        "seconds": json.dumps({k: round(v, 3) for k, v in seconds.items()}),
    }


def _case_of(name: str) -> str:
    return name.split(SEP, 1)[0]


def _scene(flat: xr.Dataset, case: str) -> Any:
    key = f"{case}{SEP}scene"
    if key not in flat.attrs:
        return None
    holder = xr.Dataset(attrs={"scene": flat.attrs[key], "scene_name": flat.attrs[f"{case}{SEP}scene_name"]})
    return heapflow.scene_of(holder)


# --------------------------------------------------------------------------------------------
# comparing
# --------------------------------------------------------------------------------------------


@dataclass
class Row:
    name: str
    shape: str
    abs_diff: float
    rel_diff: float
    ok: bool
    note: str = ""


def compare_values(name: str, ref: np.ndarray, new: np.ndarray) -> Row:
    shape = "x".join(str(n) for n in ref.shape) or "()"
    if ref.shape != new.shape:
        return Row(name, shape, math.nan, math.nan, False, f"shape {new.shape} != reference {ref.shape}")
    if ref.dtype.kind != new.dtype.kind:
        return Row(name, shape, math.nan, math.nan, False, f"dtype {new.dtype} != reference {ref.dtype}")
    a = np.asarray(ref, dtype=np.float64)
    b = np.asarray(new, dtype=np.float64)
    if a.size == 0:
        return Row(name, shape, 0.0, 0.0, True)
    same_nan = np.array_equal(np.isnan(a), np.isnan(b))
    finite = np.isfinite(a) & np.isfinite(b)
    same_inf = np.array_equal(a[~finite & ~np.isnan(a)], b[~finite & ~np.isnan(b)])
    diff = np.abs(a[finite] - b[finite])
    abs_diff = float(diff.max()) if diff.size else 0.0
    scale = float(np.abs(a[finite]).max()) if diff.size else 0.0
    rel_diff = abs_diff / scale if scale > 0 else (0.0 if abs_diff == 0 else math.inf)
    ok = same_nan and same_inf and abs_diff <= RTOL * scale + ATOL
    note = "" if same_nan else "NaN positions differ"
    note = note if same_inf else (note + "; " if note else "") + "infinities differ"
    if np.isnan(a).all() and same_nan:
        note = "all NaN"
    return Row(name, shape, abs_diff, rel_diff, ok, note)


def compare(ref: xr.Dataset, new: xr.Dataset) -> tuple[list[Row], list[str]]:
    """Per-variable rows, and the other mismatches (variable sets, text, attributes, scenes)."""
    rows: list[Row] = []
    problems: list[str] = []
    ref_names = {str(n) for n in ref.variables}
    new_names = {str(n) for n in new.variables}
    for name in sorted(ref_names - new_names):
        problems.append(f"{name}: in the reference, not computed now")
    # variables computed now and not in the reference (a new result of this version) are listed by
    # added_variables() and do not fail; every reference variable must still be computed and match
    # in the order computed, case by case (netCDF puts the dimension coordinates last)
    order = {case: i for i, case in enumerate(dict.fromkeys(_case_of(str(n)) for n in new.variables))}
    names = [str(n) for n in new.variables if str(n) in ref_names]
    names.sort(key=lambda n: order[_case_of(n)])  # stable: keeps the order within a case
    for name in names:
        ref_dims = tuple(str(d).split(SEP, 1)[1] for d in ref[name].dims)
        new_dims = tuple(str(d).split(SEP, 1)[1] for d in new[name].dims)
        row = compare_values(name, ref[name].values, new[name].values)
        if ref_dims != new_dims:
            row.ok = False
            row.note = f"dims {new_dims} != reference {ref_dims}"
        rows.append(row)
    if ref.attrs.get("cases") != new.attrs.get("cases"):
        problems.append("the case definitions (CASES: scenes, overrides, vary) differ from the reference's")
    skip = ("scene", "scene_name")
    ref_attrs = {k: str(v) for k, v in ref.attrs.items() if SEP in k and k.split(SEP, 1)[1] not in skip}
    new_attrs = {k: str(v) for k, v in new.attrs.items() if SEP in k and k.split(SEP, 1)[1] not in skip}
    for key in sorted(ref_attrs.keys() | new_attrs.keys()):
        if key not in ref_attrs and key.split(SEP, 1)[0] in {_case_of(str(n)) for n in ref.variables}:
            continue  # an attribute added since, of a known case: listed by added_attributes(), not failed
        if ref_attrs.get(key) != new_attrs.get(key):
            problems.append(f"{key}: {new_attrs.get(key)!r} != reference {ref_attrs.get(key)!r}")
    for case in sorted({_case_of(k) for k in ref.attrs if k.endswith(f"{SEP}scene")}):
        if _scene(ref, case) != _scene(new, case):
            problems.append(f"{case}: the scene (heapflow.scene_of) differs from the reference's")
    return rows, problems


def added_variables(ref: xr.Dataset, new: xr.Dataset) -> list[str]:
    """The variables computed now that the reference has not got: new in this version, listed, not failed.

    Only whole variables count; a reference variable with another shape, dtype or dimensions, a
    missing one, or a changed or added attribute still fails (see :func:`compare`)."""
    return sorted({str(n) for n in new.variables} - {str(n) for n in ref.variables})


def added_attributes(ref: xr.Dataset, new: xr.Dataset) -> list[str]:
    """The attributes (``case__attr__name``, ``case__text__name``) of a case the reference has, that the
    reference has not got: new in this version, listed, not failed.  A changed or missing one fails."""
    cases = {_case_of(str(n)) for n in ref.variables}
    return sorted(
        k for k in new.attrs if SEP in k and k not in ref.attrs and _case_of(k) in cases and not k.endswith("scene")
    )


def print_added(added: Sequence[str], attributes: Sequence[str], new: xr.Dataset) -> None:
    if not added and not attributes:
        return
    print(
        f"\nnew in this version ({len(added)} variables, {len(attributes)} attributes not in the reference; "
        "listed, not compared):"
    )
    for name in added:
        shape = "x".join(str(n) for n in new[name].shape) or "()"
        value = f" = {float(new[name].values):.6g}" if new[name].ndim == 0 else ""
        print(f"  {name:40s} {shape:>9s}{value}")
    for key in attributes:
        print(f"  {key:40s}    (attr) = {str(new.attrs[key])!r}")


def _fmt(value: float) -> str:
    return f"{value:9.2e}" if not math.isnan(value) else "      nan"


def print_table(rows: Sequence[Row], problems: Sequence[str], show: Callable[[Row], bool]) -> None:
    width = max((len(r.name) for r in rows), default=10)
    print(f"{'variable':{width}s}  {'shape':>9s}  {'max|diff|':>9s}  {'rel':>9s}  result")
    case = ""
    for row in rows:
        if not show(row):
            continue
        if _case_of(row.name) != case:
            if case:
                print()
            case = _case_of(row.name)
        status = "ok" if row.ok else "FAIL"
        note = f"  ({row.note})" if row.note else ""
        print(f"{row.name:{width}s}  {row.shape:>9s}  {_fmt(row.abs_diff)}  {_fmt(row.rel_diff)}  {status}{note}")
    for problem in problems:
        print(f"FAIL {problem}")


def print_summary(rows: Sequence[Row]) -> None:
    """One line per case: how many variables, the largest differences, how many fail."""
    print(f"\n{'case':26s}  {'vars':>4s}  {'max|diff|':>9s}  {'max rel':>9s}  result")
    for case in dict.fromkeys(_case_of(r.name) for r in rows):
        mine = [r for r in rows if _case_of(r.name) == case]
        abs_diff = max((r.abs_diff for r in mine if not math.isnan(r.abs_diff)), default=0.0)
        rel_diff = max((r.rel_diff for r in mine if not math.isnan(r.rel_diff)), default=0.0)
        failed = sum(not r.ok for r in mine)
        status = "ok" if not failed else f"FAIL ({failed})"
        print(f"{case:26s}  {len(mine):4d}  {_fmt(abs_diff)}  {_fmt(rel_diff)}  {status}")


# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--write-reference", action="store_true", help="compute and write the reference file")
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE, help="reference netCDF file")
    parser.add_argument("--failures-only", action="store_true", help="list only the variables that fail")
    args = parser.parse_args(argv)

    print(f"heapflow {heapflow.__version__} imported from {Path(heapflow.__file__).parent}")
    if not args.write_reference and not args.reference.is_file():
        print(f"no reference file {args.reference}; make one with --write-reference on the old code")
        return 2
    started = time.perf_counter()
    datasets, seconds = compute_all()
    flat = flatten(datasets)
    total = time.perf_counter() - started
    print(f"computed {len(CASES)} cases ({len(datasets)} datasets, {len(flat.variables)} variables) in {total:.1f} s")

    flat.attrs.update(provenance(seconds))
    if args.write_reference:
        encoding = {str(name): {"_FillValue": None} for name in flat.variables}
        flat.to_netcdf(args.reference, format="NETCDF4", engine="netcdf4", encoding=encoding)
        print(f"wrote {args.reference}")
        return 0

    ref = xr.load_dataset(args.reference, engine="netcdf4")
    print(f"reference {args.reference}: {ref.attrs.get('created_by', '?')}")
    rows, problems = compare(ref, flat)
    print_table(rows, problems, (lambda r: not r.ok) if args.failures_only else (lambda r: True))
    print_summary(rows)
    added = added_variables(ref, flat)
    print_added(added, added_attributes(ref, flat), flat)
    failed = sum(not r.ok for r in rows)
    worst = max((r.rel_diff for r in rows if not math.isnan(r.rel_diff)), default=0.0)
    print(
        f"{len(rows)} variables compared, {failed} beyond {RTOL:g} * max|ref|, {len(problems)} other mismatches; "
        f"largest relative difference {worst:.2e}; {len(added)} new variables"
    )
    if failed or problems:
        print("FAILED: the numbers differ from the reference")
        return 1
    print("PASSED: every number agrees with the reference")
    return 0


if __name__ == "__main__":  # the guard heapflow.sweep's spawned dask workers need
    sys.exit(main())

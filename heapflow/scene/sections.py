"""The sections of a scene, one frozen dataclass each, every key declared once with its type and metadata.

A field's annotation is the type of its value (a ``Literal`` lists the choices of a
key); its metadata (:mod:`heapflow.scene.schema`) the unit, description, allowed
values and check.  ``heapflow.scene.SCHEMA`` is derived from these classes.
SI units throughout (m, s); energies per unit weight are heights in m, as in the
paper after dividing by ``m g``.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from .schema import choice, integer, names, number, number_or_inf, quoted

__all__ = [
    "ENGINES",
    "JUMP_LAWS",
    "OUTPUT_FIELDS",
    "SOLVERS",
    "Automaton",
    "Boundary",
    "Cell",
    "Dynamics",
    "Engine",
    "Funnel",
    "JumpLaw",
    "Material",
    "Noise",
    "Numerics",
    "Output",
    "OutputField",
    "Position",
    "Solver",
    "Source",
]

# --------------------------------------------------------------------------
# the choices
# --------------------------------------------------------------------------

#: How the jump length delta of a grain depends on its energy (``material.jump_law``).
JumpLaw = Literal["constant", "energy"]
#: Where grains are poured (``source.position``).
Position = Literal["center", "side"]
#: What the funnel does as the heap rises (``source.funnel``).
Funnel = Literal["tracking", "fixed"]
#: What the cell's edges do (``cell.boundary``).
Boundary = Literal["walls", "open"]
#: Randomness in the automaton's rules (``automaton.noise``).
Noise = Literal["none", "threshold", "jump"]
#: What computes a run (the top-level ``engine``).
Engine = Literal["pde", "automaton"]
#: Fields that an output file can hold; ``output.variables`` selects among them.
OutputField = Literal["height", "energy", "slope", "critical_slope"]
#: Time steppers ``numerics.solver`` may name (described in :data:`SOLVERS`).
Solver = Literal[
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
    "quasi-static",
]

#: The norms of the local error over the cells, ``numerics.error_norm`` (:mod:`heapflow.numerics.norms`).
ErrorNorm = Literal["volume", "rms"]

#: The time steppers, the one list of them: ``heapflow.engines.pde.solvers`` maps each name to the
#: factory of its solver and refuses to import when the two lists differ.
SOLVERS: dict[Solver, str] = {
    "auto": "heapflow's choice: bdf2, or quasi-static for dynamics.mobility = inf",
    "euler": "py-pde's explicit Euler stepper (numerics.dt, bound by its stability limit)",
    "runge-kutta": "py-pde's adaptive explicit Runge-Kutta stepper (tolerance numerics.rtol)",
    "adams-bashforth": "py-pde's explicit Adams-Bashforth stepper (numerics.dt, bound by its stability limit)",
    "implicit": "py-pde's implicit (backward Euler) stepper",
    "crank-nicolson": "py-pde's Crank-Nicolson stepper",
    "scipy": "scipy's BDF through py-pde's ScipySolver, restarted at every interrupt",
    "scipy-sparse": "scipy's BDF through py-pde's ScipySolver with the Jacobian's sparsity pattern",
    "persistent-bdf": "scipy's BDF (order 1 to 5) kept alive for the whole run, with the compiled Jacobian",
    "bdf2": "heapflow's variable-step BDF2 with a damped Newton method on the banded Jacobian, one compiled loop",
    "quasi-static": "heapflow's critical-state solver of the limit dynamics.mobility = inf: each step the L2 "
    "projection onto the surfaces nowhere steeper than critical (isotonic regression), step doubling on "
    "numerics.rtol and atol",
}

#: The jump laws of ``material.jump_law``: the jump length delta of a grain of energy e per unit weight.
JUMP_LAWS: dict[JumpLaw, str] = {
    "constant": "delta = jump_length",
    "energy": "delta = jump_length + jump_growth * e",
}

OUTPUT_FIELDS: tuple[OutputField, ...] = typing.get_args(OutputField)
ENGINES: tuple[Engine, ...] = typing.get_args(Engine)

for _table, _type in ((SOLVERS, Solver), (JUMP_LAWS, JumpLaw)):
    if tuple(_table) != typing.get_args(_type):  # pragma: no cover - a declaration error
        raise TypeError(f"the names {tuple(_table)} differ from the choices {typing.get_args(_type)}")


def _variables_ok(value: tuple[str, ...]) -> bool:
    return bool(value) and len(set(value)) == len(value) and all(n in OUTPUT_FIELDS for n in value)


# --------------------------------------------------------------------------
# the sections
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Material:
    """``[material]``: the grains' collisions and trapping, and the closure's coefficient."""

    restitution: float = field(
        metadata=number("1", "with 0 < r < 1", lambda v: 0 < v < 1, "effective restitution coefficient r of a jump")
    )
    trap_energy: float = field(
        metadata=number("m", "> 0 (m)", lambda v: v > 0, "trapping energy per unit weight u below which a grain stops")
    )
    jump_length: float = field(
        metadata=number("m", "> 0 (m)", lambda v: v > 0, "characteristic jump length delta of a flowing grain")
    )
    gamma: float = field(
        metadata=number(
            "1", "> 0", lambda v: v > 0, "phenomenological slope-relaxation coefficient Gamma of the closure"
        )
    )
    jump_law: JumpLaw = field(
        default="constant",
        metadata=choice(
            f"jump length of a grain: constant ({JUMP_LAWS['constant']}) "
            f"or growing with its energy ({JUMP_LAWS['energy']})"
        ),
    )
    jump_growth: float = field(
        default=0.0,
        metadata=number(
            "1",
            ">= 0",
            lambda v: v >= 0,
            "beta in delta(e) = jump_length + beta e (e per unit weight, a length); 0 unless jump_law is energy",
        ),
    )


@dataclass(frozen=True)
class Source:
    """``[source]``: the funnel the grains fall from."""

    drop_height: float = field(
        metadata=number(
            "m",
            ">= 0 (m)",
            lambda v: v >= 0,
            "fall height Z0 from the funnel to the heap top; impact energy per unit weight e0 = Z0",
        )
    )
    flux: float = field(
        metadata=number(
            "m2 s-1",
            "> 0 (m2 s-1)",
            lambda v: v > 0,
            "area flux W into the cell's cross-section: volume flux / (thickness * packing fraction)",
        )
    )
    position: Position = field(default="center", metadata=choice("where grains are poured"))
    funnel: Funnel = field(
        default="tracking", metadata=choice("tracking: Z0 stays constant; fixed: Z0 falls as the heap rises")
    )
    radius: float = field(
        default=0.0,
        metadata=number(
            "m", ">= 0 (m)", lambda v: v >= 0, "funnel radius over which the source is spread (0: a point)"
        ),
    )


@dataclass(frozen=True)
class Cell:
    """``[cell]``: the Hele-Shaw cell."""

    width: float = field(metadata=number("m", "> 0 (m)", lambda v: v > 0, "width of the Hele-Shaw cell"))
    boundary: Boundary = field(default="walls", metadata=choice("walls: closed cell; open: grains leave at the edges"))


@dataclass(frozen=True)
class Dynamics:
    """``[dynamics]``: the rates of the transient model."""

    mobility: float = field(
        default=1e-2,
        metadata=number_or_inf(
            "m2 s-1",
            "> 0 (m2 s-1)",
            lambda v: v > 0,
            "surface mobility D: flux per unit excess slope where the surface is supercritical; inf: the "
            "quasi-static limit, no surface ever steeper than critical (docs/model.md)",
            "the quasi-static limit",
        ),
    )
    grain_speed: float = field(
        default=0.5,
        metadata=number(
            "m s-1",
            "> 0 (m s-1)",
            lambda v: v > 0,
            "speed v of the flowing grains; energy and critical slope relax at the rate v / delta",
        ),
    )


@dataclass(frozen=True)
class Numerics:
    """``[numerics]``: the grid, the time stepper and its tolerances."""

    nx: int = field(
        default=200,
        metadata=integer(
            "an integer with 3 <= nx <= 10**8", lambda v: 3 <= v <= 10**8, "number of grid cells across the cell"
        ),
    )
    solver: Solver = field(default="auto", metadata=choice("time stepper"))
    t_end: float = field(
        default=2000.0,
        metadata=number(
            "s",
            "> 0 and <= 1e15 (s)",
            lambda v: 0 < v <= 1e15,
            "simulated time at which a run stops at the latest (at most 1e15 s, some 30 million years)",
        ),
    )
    max_steps: int = field(
        default=2_000_000,
        metadata=integer(
            "an integer with 1 <= max_steps <= 10**9",
            lambda v: 1 <= v <= 10**9,
            "steps the default solver may take in a run before it stops with an error (a guard against a hang)",
        ),
    )
    dt: float = field(
        default=0.0,
        metadata=number(
            "s",
            ">= 0 (s)",
            lambda v: v >= 0,
            "time step of py-pde's explicit steppers (euler, adams-bashforth; the first step of runge-kutta);"
            " 0: half their estimated stability limit",
        ),
    )
    rtol: float = field(
        default=1e-6,
        metadata=number("1", "with 0 < rtol < 1", lambda v: 0 < v < 1, "relative tolerance of adaptive steppers"),
    )
    atol: float = field(
        default=1e-9, metadata=number("m", "> 0 (m)", lambda v: v > 0, "absolute tolerance of adaptive steppers")
    )
    error_norm: ErrorNorm = field(
        default="volume",
        metadata=choice(
            "norm of the local error over the cells for bdf2 and quasi-static (scipy's solvers use rms): volume,"
            " mean |error| / tolerance, one cell's error counts by its share of the heap; rms, the root mean square"
        ),
    )
    flux_smoothing: float = field(
        default=1e-4,
        metadata=number(
            "1",
            ">= 0",
            lambda v: v >= 0,
            "width of the C1 rounding of max(0, excess slope) in the flow law (0: plain max)",
        ),
    )
    steady_tol: float = field(
        default=1e-6,
        metadata=number(
            "1",
            "with 0 < steady_tol < 1",
            lambda v: 0 < v < 1,
            "steady when dh/dt is uniform to this fraction of W / width",
        ),
    )


@dataclass(frozen=True)
class Automaton:
    """``[automaton]``: the lattice automaton's run."""

    grains: int = field(
        default=100_000,
        metadata=integer(
            "an integer with 1 <= grains <= 10**15", lambda v: 1 <= v <= 10**15, "grains poured in an automaton run"
        ),
    )
    snapshot_every: int = field(
        default=1000,
        metadata=integer(
            "an integer with 1 <= snapshot_every <= 10**15",
            lambda v: 1 <= v <= 10**15,
            "grains between two snapshots of an automaton run",
        ),
    )
    seed: int = field(
        default=0,
        metadata=integer(
            "an integer with 0 <= seed < 2**63",
            lambda v: 0 <= v < 2**63,
            "seed of the automaton's random generator (left/right choice, noise)",
        ),
    )
    noise: Noise = field(
        default="none",
        metadata=choice("randomness in the rules: none, a random trap threshold, or a random jump of 1 or 2 columns"),
    )
    noise_amplitude: float = field(
        default=0.0,
        metadata=number(
            "1",
            "with 0 <= amplitude < 1",
            lambda v: 0 <= v < 1,
            "threshold: u varies uniformly by +- amplitude * u; jump: probability of a double jump",
        ),
    )
    height_step: float = field(
        default=1.0,
        metadata=number(
            "1",
            "with 0 < height_step <= 1",
            lambda v: 0 < v <= 1,
            "height a grain adds to its column, in jump lengths (a = height_step * delta; 1 = square grains)",
        ),
    )


@dataclass(frozen=True)
class Output:
    """``[output]``: what a run writes."""

    interval: float = field(
        default=10.0, metadata=number("s", "> 0 (s)", lambda v: v > 0, "simulated time between two snapshots")
    )
    max_bytes: float = field(
        default=4e9,
        metadata=number(
            "bytes",
            "> 0 (bytes)",
            lambda v: v > 0,
            "largest output a job may write; larger ones are refused before they start",
        ),
    )
    variables: tuple[OutputField, ...] = field(
        default=("height", "energy", "slope"),
        metadata=names(
            "fields written to the output file",
            "a non-empty list without repeats drawn from " + quoted(OUTPUT_FIELDS),
            _variables_ok,
            example=("height", "energy"),
        ),
    )

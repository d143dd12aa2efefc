r"""Compiled compositions of the process kernels, cached on disk across processes.

A model is a composition of process kernels chosen at run time (energy law,
closure, inflow, edge, source).  numba caches a compiled function on disk only
when it is defined in a file and calls the other compiled functions as module
globals; a closure over kernels is compiled anew in every Python process (about
1.9 s for the right-hand side and its Jacobian loop).  So each composition is
written once, as a small generated module in the cache directory, and imported;
numba then caches its functions beside it.

The module defines

* ``impl(state, t, dx, pe, pc, pf, pin, psrc, weights, pedge, q0)``: the right-hand
  side (docs/model.md), face slopes, the flow law's fluxes, the energy and
  closure rates and the flux divergence;
* ``band(state, t, args, b, out, kl, ku)``: its Jacobian on the band ``-ku <= i - j <= kl``
  (``kl, ku <= b``) by ``kl + ku + 1`` coloured forward differences in the interleaved
  ordering, ``out[b + i - j, j] = d rate_i / d y_j`` (see
  :mod:`heapflow.jacobian`);
* ``integrate(...)``: the compiled BDF2 loop of :mod:`heapflow.implicit`
  (its source, with this composition's ``impl`` and ``band``).

The file's name hashes the composition and the source of :mod:`heapflow.processes`
and of this module, so an edited kernel never meets a stale cache.  The directory
is ``$HEAPFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/heapflow`` (``~/.cache/heapflow``);
where it cannot be written the same source is compiled in memory (per process).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import numba as nb

from ..model import processes
from ..model.processes import _flow_kernel
from . import banded, bdf2

__all__ = ["cache_dir", "compiled_parts", "composition", "make_evolution_rate"]

BODY = """\
import math

import numba as nb
import numpy as np

{imports}

# Relative step of the differences: far below sqrt(eps), because where the surface flows
# its excess slope z sits inside the flow law's C1 ramp (z ~ W / D can be 1/20 of the
# ramp's width), where F' changes by 100 % over z; a step of sqrt(eps) max|h| moved z by
# several % of itself there.  1e-3 sqrt(eps) moves it by ~1e-4 of itself, while the
# rounding of the rates stays ~1e-5 of the entries (docs/stability.md).
STEP = 1e-3 * math.sqrt(np.finfo(np.float64).eps)


{imports_implicit}


@nb.njit(cache={cache})
def impl(state, t, dx, pe, pc, pf, pin, psrc, weights, pedge, q0):
    h = state[0]
    e = state[1]
    g = state[2]
    n = h.size
    out = np.empty_like(state)
    s = np.empty(n + 1)
    q = np.empty(n + 1)
    s[0] = 0.0
    for f in range(1, n):
        s[f] = (h[f - 1] - h[f]) / dx
    q[0] = q0
    g_flow = referred_kernel(e, g, pc)  # g as the flow sees it: g itself, or g delta_0 / delta(e)
    q[n] = edge_kernel(h, g_flow, s, dx, pedge)  # also sets s[n]
    e_in = inflow_kernel(h, t, pin)
    energy_kernel(e, s, e_in, dx, pe, out[1])
    closure_kernel(e, g, e_in, dx, pc, out[2])
    flow_kernel(h, g_flow, s, pf, q)
    dh = out[0]
    for c in range(n):
        dh[c] = (q[c] - q[c + 1]) / dx
    cell_kernel(dh, psrc, weights)
    return out


@nb.njit(cache={cache})
def band(state, t, args, b, out, kl, ku):
    nf, n = state.shape
    m = nf * n
    work = state.copy()
    f0 = impl(work, t, *args)
    scale = np.empty(nf)
    for k in range(nf):
        big = 0.0
        for c in range(n):
            big = max(big, abs(state[k, c]))
        scale[k] = big
    colours = min(kl + ku + 1, m)  # columns this far apart share no row
    steps = np.empty(m)
    for col in range(colours):
        for j in range(col, m, colours):
            k, c = j % nf, j // nf
            work[k, c] = state[k, c] + STEP * max(abs(state[k, c]), scale[k], 1e-30)
            steps[j] = work[k, c] - state[k, c]  # the step as represented
        f1 = impl(work, t, *args)
        for j in range(col, m, colours):
            k, c = j % nf, j // nf
            work[k, c] = state[k, c]
            for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
                out[b + i - j, j] = (f1[i % nf, i // nf] - f0[i % nf, i // nf]) / steps[j]
    # closed cell: the height rows of a column sum to zero; remove the round-off residue
    # (an outflow's sum is not round-off and is kept)
    for j in range(m):
        total = 0.0
        size = 0.0
        for i in range(max(0, j - ku), min(m - 1, j + kl) + 1):
            if i % nf == 0:
                total += out[b + i - j, j]
                size += abs(out[b + i - j, j])
        if abs(total) <= 1e-3 * size:
            own = nf * (j // nf)
            out[b + own - j, j] -= total
    return colours + 1


{integrate}"""

#: The roles of the kernels, in the order :func:`composition` takes them.
ROLES = ("energy_kernel", "closure_kernel", "referred_kernel", "inflow_kernel", "edge_kernel", "cell_kernel")


def cache_dir() -> Path:
    """Where generated compositions and numba's cache of them live."""
    if "HEAPFLOW_CACHE_DIR" in os.environ:
        return Path(os.environ["HEAPFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "heapflow"


def _source(kernels: tuple[Any, ...], cache: bool) -> str:
    lines = []
    for role, kernel in (*zip(ROLES, kernels, strict=True), ("flow_kernel", _flow_kernel)):
        function = getattr(kernel, "py_func", kernel)
        lines.append(f"from {function.__module__} import {function.__name__} as {role}")
    return BODY.format(
        imports="\n".join(lines),
        imports_implicit=f"from heapflow.numerics.bdf2 import {', '.join(bdf2.TEMPLATE_IMPORTS)}",
        integrate=f"@nb.njit(cache={cache})\n" + bdf2.template_source(),
        cache=cache,
    )


def _fingerprint(source: str) -> str:
    digest = hashlib.sha256(source.encode())
    for file in (processes.__file__, bdf2.__file__, banded.__file__, __file__):
        digest.update(Path(str(file)).read_bytes())
    return digest.hexdigest()[:20]


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache finds the module's globals by its name
    spec.loader.exec_module(module)
    return module


@functools.cache
def composition(*kernels: Any) -> Any:
    """The compiled ``impl`` and ``band`` for one combination of kernels (see the module docstring)."""
    if len(kernels) != len(ROLES):
        raise TypeError(f"composition takes the kernels {', '.join(ROLES)}")
    source = _source(kernels, cache=True)
    name = f"heapflow_composition_{_fingerprint(source)}"
    directory = cache_dir()
    path = directory / f"{name}.py"
    try:
        if not path.exists():
            directory.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile("w", dir=directory, suffix=".tmp", delete=False) as tmp:
                tmp.write("# generated by heapflow.compiled; safe to delete\n" + source)
            os.replace(tmp.name, path)  # atomic: concurrent workers write the same text
        module = _load(path, name)
        return SimpleNamespace(impl=module.impl, band=module.band, integrate=module.integrate, path=path)
    except OSError:  # cache directory not writable: compile in memory, per process
        namespace: dict[str, Any] = {}
        exec(compile(_source(kernels, cache=False), f"<{name}>", "exec"), namespace)
        return SimpleNamespace(
            impl=namespace["impl"], band=namespace["band"], integrate=namespace["integrate"], path=None
        )


def compiled_parts(model: Any) -> tuple[Any, tuple[Any, ...]]:
    """``(impl, args)`` with ``impl(state, t, *args)`` the model's compiled right-hand side.

    ``impl`` is compiled once per combination of kernels and cached on disk; ``args``
    holds the model's parameters (:meth:`heapflow.model.HeapModel.compiled_args`).
    Compiled integrators call it directly.
    """
    return composition(*model.kernels).impl, model.compiled_args()


def make_evolution_rate(model: Any) -> Any:
    """A numba-compiled ``rhs(state, t)`` equal to ``model.evolution_rate`` (wraps :func:`compiled_parts`)."""
    impl, (dx, pe, pc, pf, pin, psrc, weights, pedge, q0) = compiled_parts(model)

    @nb.njit
    def rhs(state, t):  # pragma: no cover - compiled
        return impl(state, t, dx, pe, pc, pf, pin, psrc, weights, pedge, q0)

    return rhs

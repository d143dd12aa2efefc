"""Every variable heapflow writes, declared once with its units and meaning.

Like landlab's field registry: a Dataset that heapflow writes may only hold
variables declared here, and :func:`heapflow.output.annotate` copies their
``units``, ``long_name`` and ``comment`` onto the Dataset.  A test checks that
every declaration is complete and that every written variable is declared.
Units follow UDUNITS as CF asks (``"1"`` for dimensionless numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["VARIABLES", "Variable"]


@dataclass(frozen=True)
class Variable:
    """Declaration of one output variable."""

    units: str
    long_name: str
    comment: str


VARIABLES: dict[str, Variable] = {
    # coordinates
    "x": Variable("m", "position x", "position across the cell: cell centre, 0 at the left wall"),
    "distance": Variable("m", "distance from the source", "|x - x_source|; the source is at the centre or x = 0"),
    "t": Variable("s", "simulation time", "time since pouring started"),
    # fields
    "height": Variable(
        "m",
        "surface height",
        "height of the heap surface; transient run: above the floor of the cell; analytic steady profile: relative to "
        "the surface at the source",
    ),
    "energy": Variable(
        "m",
        "energy per unit weight",
        "kinetic energy of the flowing grains per unit weight, e / (m g); equals the drop height Z0 at the source and "
        "tends to the trap energy u",
    ),
    "slope": Variable(
        "1",
        "downhill slope",
        "surface slope away from the source, -dh/d(distance) = gamma / delta; tends to theta_c",
    ),
    "critical_slope": Variable(
        "1",
        "critical slope",
        "set by the energy field: g / delta (g / delta(e) with energy-dependent jumps); the surface flows where it is "
        "steeper than this "
        "(transient model)",
    ),
    "drop_height": Variable(
        "m",
        "fall height Z0(t)",
        "fall height of the grains onto the heap top: Z0(t) = Z0 - h(source, t) for a fixed funnel",
    ),
    "outflow": Variable(
        "m2 s-1",
        "outflow over the open edges",
        "area flux of grains leaving the cell's cross-section over its open edges (both edges for a centre "
        "pour), the model's edge flux at the snapshot; the inflow on the same scale is W; open cells only",
    ),
    "cumulative_outflow": Variable(
        "m2",
        "outflow over the open edges integrated from the start",
        "area of grains that have left the cell's cross-section over its open edges since t = 0: integrated by "
        "the stepper with the heights (bdf2, the default: the BDF2 formula itself), else by the trapezoidal rule "
        "over the snapshots (the file's outflow_integration says which); open cells only",
    ),
    "model_state": Variable(
        "m",
        "full state of the transient model",
        "height on the computed cells, energy and critical slope variable g on their faces; partial files only, "
        "for --resume",
    ),
    # derived results of a run
    "translation_speed": Variable(
        "m s-1",
        "rise speed",
        "speed at which the steady profile rises: least-squares c of h(x, t) = H(x) + c t over the steady window; W / "
        "width in a closed cell",
    ),
    "steady_shape": Variable(
        "m", "steady shape", "co-moving steady shape of the heap: H(x) - mean(H) of the least-squares rigid translation"
    ),
    "steady_time": Variable(
        "s", "steady time", "time at which the state became steady: the first of the steady checks in a row"
    ),
    "translation_residual": Variable(
        "1",
        "misfit of the rigid translation",
        "max |h - H - c t| over the steady window, relative to the relief of the steady shape",
    ),
    # the translating state solved directly (heapflow.translating_state)
    "fixed_point_iterations": Variable(
        "1",
        "pseudo steps of the translating-state solve",
        "pseudo-transient continuation steps accepted (the last ones Newton steps) until the update fell below "
        "1e-11 of the fields' scales",
    ),
    "fixed_point_residual": Variable(
        "s-1",
        "co-moving rate left at the translating state",
        "max over cells and fields of |f - c u| over the field's scale (relief, max |e|, max |g|) at the solution; "
        "0 at an exact fixed point",
    ),
    "eigenvalue_real": Variable(
        "s-1",
        "real part of the co-moving Jacobian's leading eigenvalues",
        "growth rates of the modes about the translating state, largest first (translation's zero left out): all "
        "negative for a state the transient settles on",
    ),
    "eigenvalue_imag": Variable(
        "s-1",
        "imaginary part of the co-moving Jacobian's leading eigenvalues",
        "angular frequencies of the same modes (a pair +- for an oscillating mode)",
    ),
    "leading_eigenvalue_real": Variable(
        "s-1",
        "real part of the co-moving Jacobian's leading eigenvalue",
        "growth rate of the slowest-decaying mode about the translating state (translation's zero left out), "
        "eigenvalue_real of mode 0: negative for a state the transient settles on; a steady sweep's members",
    ),
    "leading_eigenvalue_imag": Variable(
        "s-1",
        "imaginary part of the co-moving Jacobian's leading eigenvalue",
        "angular frequency of the same mode (nonzero for an oscillating mode, e.g. a Hopf pair); a steady sweep's "
        "members",
    ),
    "mass_balance_error": Variable(
        "1",
        "relative error of the mass balance",
        "closed cells: max over t of |integral of h dx - W t| / (W t_end); open cells: max over t of "
        "|W (t - t_0) - O(t) - (A(t) - A(t_0))| / (W (t_end - t_0)), A the integral of h dx and O the "
        "cumulative_outflow",
    ),
    "analytic_theta_c": Variable(
        "1",
        "analytic angle of repose theta_c of the scene",
        "of the scene's steady model, as in the steady profile: (1 - r) u / (r delta) (delta(u) with "
        "energy-dependent jumps); what the fitted theta_c of steady_shape is compared with",
    ),
    "analytic_xi_plus": Variable(
        "m",
        "analytic slow decay length xi_+ of the scene",
        "of the scene's steady model, as in the steady profile: -delta / Re(lambda_+); what the fitted xi of "
        "steady_shape is compared with",
    ),
    "deviation_from_analytic": Variable(
        "1",
        "deviation from the analytic profile",
        "of the steady shape: max |steady_shape - steady profile| / its relief, both means removed; the closed form, "
        "or the "
        "numerical profile for material.jump_law = energy; finite mobility and grid",
    ),
    "deviation_from_finite_mobility": Variable(
        "1",
        "deviation from the finite-mobility steady profile",
        "of the steady shape: max |steady_shape - translating state of the same scene at its mobility D| / its "
        "relief, both means removed (FiniteMobilitySteady, the flux-corrected steady ODEs); the grid's error "
        "alone; NaN for an open cell or a funnel (source.radius > 0)",
    ),
    # a sweep: one value per member, along a dimension per varied scene key
    "status": Variable(
        "1",
        "status of the sweep member",
        "flag: 0 pending (not run yet), 1 done, 2 failed (see message); written without units, as CF asks of flags",
    ),
    "message": Variable(
        "1",
        "what went wrong in the sweep member",
        "the error of a failed member, then the first warning its run raised; for a member done, the first warning; "
        "empty when the member ran cleanly; text, written without units",
    ),
    "stop_reason": Variable(
        "1",
        "why the member's run stopped",
        "the run's stop_reason attribute, e.g. steady: ... or Reached final time; text, written without units",
    ),
    "member_wall_time": Variable("s", "wall time of the member's run", "on its worker, loading the scene included"),
    # constants of the steady model
    "theta_c": Variable("1", "angle of repose theta_c", "the asymptotic slope, theta_c = (1 - r) u / (r delta)"),
    "xi_plus": Variable("m", "slow decay length xi_+", "of the slow relaxation mode: xi_+ = -delta / Re(lambda_+)"),
    "xi_minus": Variable("m", "fast decay length xi_-", "of the fast relaxation mode: xi_- = -delta / Re(lambda_-)"),
    "eigenvalue_plus_real": Variable(
        "1",
        "real part of the eigenvalue lambda_+ of the relaxation matrix",
        "lambda = (r - 1 +- sqrt((1 - r)^2 - 4 r Gamma)) / 2, per jump length",
    ),
    "eigenvalue_plus_imag": Variable(
        "1", "imaginary part of the eigenvalue lambda_+ of the relaxation matrix", "zero unless (1-r)^2 < 4 r Gamma"
    ),
    "eigenvalue_minus_real": Variable(
        "1",
        "real part of the eigenvalue lambda_- of the relaxation matrix",
        "lambda = (r - 1 +- sqrt((1 - r)^2 - 4 r Gamma)) / 2, per jump length",
    ),
    "eigenvalue_minus_imag": Variable(
        "1", "imaginary part of the eigenvalue lambda_- of the relaxation matrix", "zero unless (1-r)^2 < 4 r Gamma"
    ),
    "wavelength": Variable(
        "m", "wavelength of the oscillatory relaxation", "2 pi delta / Im(lambda_+); complex regime only"
    ),
    # a fit of the paper's profile form h = A - theta_c x - theta_c xi exp(-x/xi), or of the complex regime's
    # h = A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi) (heapflow.fit_profile; its theta_c is the
    # angle of repose above, its wavelength the wavelength above; each parameter also has <name>_stderr, its
    # standard error)
    "xi": Variable(
        "m",
        "relaxation length xi",
        "of the paper's profile form h = A - theta_c x - theta_c xi exp(-x/xi): the slope theta_c (1 - exp(-x/xi)) "
        "relaxes to theta_c over xi; "
        "in the oscillating form the decay length of the envelope B exp(-x/xi), the model's xi_+ = xi_-",
    ),
    "amplitude": Variable(
        "m",
        "amplitude A",
        "of the paper's profile form h = A - theta_c x - theta_c xi exp(-x/xi): where the tail's straight line A - "
        "theta_c x meets the fit's origin (the source, or the rim of a dip)",
    ),
    "fit_rms": Variable(
        "m",
        "rms residual of the fit",
        "root mean square, of the profile against the fitted form, over the points fitted",
    ),
    "fit_misfit": Variable(
        "1",
        "misfit of the fit: rms residual over the relief of the fitted points",
        "fit_rms / (max - min of the profile over the points fitted); fit_profile warns above 1e-2",
    ),
    "oscillation_amplitude": Variable(
        "m",
        "amplitude B of the damped oscillation of the oscillating profile form",
        "h = A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi), B >= 0, at the fit's origin",
    ),
    "oscillation_phase": Variable(
        "rad",
        "phase phi of the damped oscillation of the oscillating profile form",
        "h = A - theta_c x + B exp(-x/xi) cos(2 pi x / wavelength + phi), -pi < phi <= pi, x from the fit's origin",
    ),
    "fit_start": Variable(
        "m",
        "start of the fit",
        "distance from the source where the fit starts (exclusion zone and dip): the larger of fit_profile's exclude "
        "and the rim's distance dip_extent",
    ),
    "fit_points": Variable(
        "1", "number of points fitted", "profile points from fit_start on; the two sides of a centre pour averaged"
    ),
    "fit_origin": Variable(
        "m",
        "origin of the fitted x",
        "distance from the source where the fitted x is 0: the source, or the rim of a dip (dip_extent); beyond a dip "
        "the surface is level at the rim, as the form assumes at its origin",
    ),
    "dip_depth": Variable(
        "m",
        "depth of the central dip",
        "height of the rim above the surface next to the source; 0 when the top is at the source or the rim stands "
        "less than 1 % of the relief above it",
    ),
    "dip_extent": Variable(
        "m", "distance of the rim", "distance of the rim of the central dip from the source; 0 without a dip"
    ),
}

"""Analysis of what the engines computed: the translating state, profile fits, the steady profile's Dataset.

``heapflow.analysis.plotting`` (the only module that imports matplotlib) is not imported here.
"""

from .fitting import FitWarning, detect_dip, fit_profile, fitted_curve, oscillating_form, paper_form
from .steady import steady_dataset, steady_profile
from .translating import TranslatingState, translating_state
from .translation import Translation, comoving_shape, fit_translation, mass_balance_error, shape_deviation

__all__ = [
    "FitWarning",
    "TranslatingState",
    "Translation",
    "comoving_shape",
    "detect_dip",
    "fit_profile",
    "fit_translation",
    "fitted_curve",
    "mass_balance_error",
    "oscillating_form",
    "paper_form",
    "shape_deviation",
    "steady_dataset",
    "steady_profile",
    "translating_state",
]

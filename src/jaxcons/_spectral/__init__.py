"""Mean-square analysis: second-moment operators, spectral radius, thresholds, exact moments.

Files: `operators.py` (the maps `T_tau`, their adjoints, dense references; the registry of a
model type's operator), `params.py`, `memory.py` (size checks), `geneig.py` and `sylvester.py`
(the i.i.d. generalized-eigenvalue form), `circulant.py` (the Fourier reduction of a
circulant i.i.d. network), `compiled.py`, `iid_forward.py`, `jax_apply.py`,
`radius.py` (spectral radius: dense / power / Arnoldi, and its derivative), `threshold.py`
(`tau_dagger`, `tilde_tau_dagger`, the differentiable `tau_dagger_value` and
`threshold_gradient`), `moments.py` (exact `E[d d']`, `E||d||^2`), `errors.py`.
"""

from .errors import Float64RequiredError as Float64RequiredError
from .errors import ProblemTooLargeError as ProblemTooLargeError
from .moments import SecondMoments as SecondMoments
from .moments import exact_columns as exact_columns
from .moments import exact_second_moments as exact_second_moments
from .operators import SecondMomentOperator as SecondMomentOperator
from .operators import second_moment_operator as second_moment_operator
from .radius import SpectralRadius as SpectralRadius
from .radius import spectral_radius as spectral_radius
from .radius import spectral_radius_value as spectral_radius_value
from .threshold import ThresholdGradient as ThresholdGradient
from .threshold import ThresholdResult as ThresholdResult
from .threshold import tau_dagger as tau_dagger
from .threshold import tau_dagger_value as tau_dagger_value
from .threshold import threshold_gradient as threshold_gradient
from .threshold import tilde_tau_dagger as tilde_tau_dagger

"""Back-analysis for jaxflow: fit a scene's free parameters to its observations by
gradient descent through the solver, and say how well they are determined."""

from .fit import OPTIMIZERS as OPTIMIZERS
from .fit import FitCheck as FitCheck
from .fit import FitResult as FitResult
from .fit import GaussNewton as GaussNewton
from .fit import Uncertainty as Uncertainty
from .fit import central_elasticities as central_elasticities
from .fit import elasticities as elasticities
from .fit import SlopeBreak as SlopeBreak
from .fit import fit as fit
from .fit import fit_check as fit_check
from .fit import front_crosses_breaks as front_crosses_breaks
from .fit import gauss_newton as gauss_newton
from .fit import laplace as laplace
from .fit import misfit_of as misfit_of
from .fit import one_at_a_time as one_at_a_time
from .fit import rough_elasticities as rough_elasticities
from .fit import slope_breaks as slope_breaks
from .fit import smoothness_runs as smoothness_runs
from .fit import latin_hypercube as latin_hypercube
from .problem import DEFAULT_FREE as DEFAULT_FREE
from .problem import OUTPUTS as OUTPUTS
from .problem import SETTERS as SETTERS
from .problem import Observation as Observation
from .problem import Problem as Problem
from .problem import default_bounds as default_bounds
from .problem import observations_of as observations_of

from ._identifiability import (
    Identifiability as Identifiability,
    identifiability as identifiability,
)
from ._noise import EstimatedNoise as EstimatedNoise, FitChecks as FitChecks
from .base import (
    AbstractIdentifier as AbstractIdentifier,
    identify as identify,
    registry as registry,
)
from .chebyshev import Chebyshev as Chebyshev
from .configuration_space import ConfigurationSpace as ConfigurationSpace
from .free_forced import FreeForced as FreeForced
from .output_error import OutputError as OutputError, levenberg_marquardt as levenberg_marquardt
from .parametrised import ParametrisedLeastSquares as ParametrisedLeastSquares
from .state_space import StateSpace as StateSpace
from .subspace import RealisationModel as RealisationModel, Subspace as Subspace

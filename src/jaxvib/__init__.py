"""jaxvib: identification of mass, damping and stiffness of vibrating structures, in JAX.

Importing jaxvib turns on 64-bit floats in JAX (`jax_enable_x64`): identification to
eight digits needs float64 throughout. It also turns on JAX's persistent compilation cache
in a per-user folder (see `_runtime.py` and the README: `JAXVIB_NO_CACHE=1`,
`JAXVIB_CACHE_DIR`), and, when JAX's backends have not started and no count was chosen,
one CPU device per usable core (`JAXVIB_HOST_DEVICES=1` turns that off).
"""

import jax as _jax

from . import _runtime

_jax.config.update("jax_enable_x64", True)
_runtime.setup()

from . import systems as systems  # noqa: E402
from ._design import (  # noqa: E402
    AOptimal as AOptimal,
    BangBangFamily as BangBangFamily,
    DOptimal as DOptimal,
    EOptimal as EOptimal,
    ExcitationDesign as ExcitationDesign,
    ForcePeak as ForcePeak,
    ForceRMS as ForceRMS,
    MultisineFamily as MultisineFamily,
    SweptSineFamily as SweptSineFamily,
    TotalPower as TotalPower,
    design_excitation as design_excitation,
    excitation_criterion as excitation_criterion,
)
from ._exchange import (  # noqa: E402
    from_control as from_control,
    to_control as to_control,
    to_scipy as to_scipy,
)
from ._excitation import (  # noqa: E402
    AbstractExcitation as AbstractExcitation,
    BangBang as BangBang,
    Harmonic as Harmonic,
    Impulse as Impulse,
    Multisine as Multisine,
    Sampled as Sampled,
    SweptSine as SweptSine,
)
from ._formats import (  # noqa: E402
    FrequencyResponse as FrequencyResponse,
    load_frf as load_frf,
    load_nodes as load_nodes,
    load_results as load_results,
    mode_table as mode_table,
    save_frf as save_frf,
    save_modes as save_modes,
    save_results as save_results,
)
from ._harmonic import (  # noqa: E402
    HarmonicAmplitudes as HarmonicAmplitudes,
    harmonic_amplitudes as harmonic_amplitudes,
    harmonic_forces as harmonic_forces,
    settling_time as settling_time,
)
from ._identify import (  # noqa: E402
    AbstractIdentifier as AbstractIdentifier,
    Chebyshev as Chebyshev,
    ConfigurationSpace as ConfigurationSpace,
    EstimatedNoise as EstimatedNoise,
    FitChecks as FitChecks,
    FreeForced as FreeForced,
    Identifiability as Identifiability,
    OutputError as OutputError,
    ParametrisedLeastSquares as ParametrisedLeastSquares,
    RealisationModel as RealisationModel,
    StateSpace as StateSpace,
    Subspace as Subspace,
    identifiability as identifiability,
    identify as identify,
    levenberg_marquardt as levenberg_marquardt,
)
from ._io import (  # noqa: E402
    RecordFileError as RecordFileError,
    load_record as load_record,
    save_record as save_record,
)
from ._measure import GaussianNoise as GaussianNoise, measure as measure, realised as realised  # noqa: E402
from ._model import (  # noqa: E402
    AbstractModel as AbstractModel,
    StateSpaceModel as StateSpaceModel,
    StructuralModel as StructuralModel,
)
from ._parametrised import (  # noqa: E402
    AbstractParametrisedModel as AbstractParametrisedModel,
    ParametrisedModel as ParametrisedModel,
    fe_beam as fe_beam,
    parametrised_chain as parametrised_chain,
    parametrised_truss as parametrised_truss,
    shear_building as shear_building,
)
from ._record import (  # noqa: E402
    RecordInfo as RecordInfo,
    SteadyStateRecord as SteadyStateRecord,
    TimeRecord as TimeRecord,
)
from ._simulate import (  # noqa: E402
    AbstractSimulator as AbstractSimulator,
    Diffrax as Diffrax,
    ZeroOrderHold as ZeroOrderHold,
    frequency_response as frequency_response,
    simulate as simulate,
    steady_state as steady_state,
)
from ._solution import (  # noqa: E402
    RESULTS as RESULTS,
    Identification as Identification,
    IdentificationError as IdentificationError,
)
from ._study import (  # noqa: E402
    MonteCarloResult as MonteCarloResult,
    StoreWarning as StoreWarning,
    Study as Study,
    Sweep as Sweep,
    monte_carlo as monte_carlo,
    sweep as sweep,
    use_host_devices as use_host_devices,
)
from ._uncertainty import Uncertainty as Uncertainty, cramer_rao as cramer_rao  # noqa: E402
from ._updating import (  # noqa: E402
    BandedModes as BandedModes,
    DamageLocalisation as DamageLocalisation,
    DenseModes as DenseModes,
    LCurve as LCurve,
    MeasuredModes as MeasuredModes,
    ModelUpdate as ModelUpdate,
    SubspaceModes as SubspaceModes,
    l_curve as l_curve,
    localise_damage as localise_damage,
    lowest_modes as lowest_modes,
    update_model as update_model,
)

__version__ = "0.1.0"
from ._modal import (  # noqa: E402
    DampedModes as DampedModes,
    FRFEstimate as FRFEstimate,
    ModalFit as ModalFit,
    ModePairing as ModePairing,
    StabilisationDiagram as StabilisationDiagram,
    StabilityCriteria as StabilityCriteria,
    berman_update as berman_update,
    era as era,
    fit_damped_modes as fit_damped_modes,
    frf_estimate as frf_estimate,
    mac as mac,
    mode_complexity as mode_complexity,
    mpc as mpc,
    nrmse_fit as nrmse_fit,
    pair_modes as pair_modes,
    predict as predict,
    real_modes as real_modes,
    spectral_peaks as spectral_peaks,
    stabilisation_diagram as stabilisation_diagram,
)

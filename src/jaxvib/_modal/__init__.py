from ._solution import DampedModes as DampedModes, ModalFit as ModalFit
from .berman import berman_update as berman_update
from .era import era as era
from .fit import fit_damped_modes as fit_damped_modes
from .frf import FRFEstimate as FRFEstimate, frf_estimate as frf_estimate
from .spectral import spectral_peaks as spectral_peaks
from .stabilisation import (
    StabilisationDiagram as StabilisationDiagram,
    StabilityCriteria as StabilityCriteria,
    stabilisation_diagram as stabilisation_diagram,
)
from .validation import (
    ModePairing as ModePairing,
    mac as mac,
    mode_complexity as mode_complexity,
    mpc as mpc,
    nrmse_fit as nrmse_fit,
    pair_modes as pair_modes,
    predict as predict,
    real_modes as real_modes,
)

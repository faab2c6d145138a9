from ._solution import DampedModes as DampedModes, ModalFit as ModalFit
from .berman import berman_update as berman_update
from .era import era as era
from .fit import fit_damped_modes as fit_damped_modes
from .spectral import spectral_peaks as spectral_peaks

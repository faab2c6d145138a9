from ._banded import BandedModes as BandedModes
from ._eigen import (
    DenseModes as DenseModes,
    SubspaceModes as SubspaceModes,
    lowest_modes as lowest_modes,
)
from ._modes import MeasuredModes as MeasuredModes
from .damage import DamageLocalisation as DamageLocalisation, localise_damage as localise_damage
from .update import (
    LCurve as LCurve,
    ModelUpdate as ModelUpdate,
    explain_update as explain_update,
    l_curve as l_curve,
    update_model as update_model,
)

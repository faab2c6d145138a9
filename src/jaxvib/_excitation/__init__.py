from .bang_bang import BangBang as BangBang
from .base import AbstractExcitation as AbstractExcitation
from .harmonic import Harmonic as Harmonic
from .impulse import Impulse as Impulse
from .multisine import Multisine as Multisine
from .sampled import Sampled as Sampled
from .swept_sine import SweptSine as SweptSine

"""Sections of `jaxvib reproduce`: each module's `run()` returns a `Report` of the paper's
numbers beside jaxvib's. Register a new section by adding one line to `SECTIONS`."""

from . import chebyshev, free_forced, harmonic, table1, transient
from ._report import Check as Check, Report as Report

SECTIONS = {
    "table1": table1.run,
    "transient": transient.run,
    "chebyshev": chebyshev.run,
    "harmonic": harmonic.run,
    "free_forced": free_forced.run,
}

"""Sections of `jaxvib reproduce`: each module's `run()` returns a `Report` of the paper's
numbers beside jaxvib's. Register a new section by adding one line to `SECTIONS`."""

from . import chebyshev, table1
from ._report import Check as Check, Report as Report

SECTIONS = {
    "table1": table1.run,
    "chebyshev": chebyshev.run,
}

"""Table 1: undamped natural frequencies of the four example structures."""

import numpy as np

from .. import systems
from ._report import Check, Report

PRINTED = {
    "spring-mass": [0.1107, 0.3284, 0.5349, 0.7232, 0.8868, 1.0203, 1.1190, 1.1796],
    "plane truss": [0.0, 0.0, 0.0, 0.4592, 0.8485, 0.8485, 0.8485, 1.1086],
    "cantilever beam": [5.6105, 35.1607, 98.4510, 192.9246, 318.9182, 476.4086],
    # In the paper's (printed) order: modes (1,1), (2,1), (1,2), (2,2), (1,3), (2,3).
    "membrane": [21.0028, 41.9173, 21.1783, 42.0055, 21.4676, 42.1521],
}


def run() -> Report:
    rep = Report("Table 1: undamped natural frequencies (rad/s)")
    computed = {
        "spring-mass": np.asarray(systems.spring_mass_chain().natural_frequencies()),
        "plane truss": np.asarray(systems.plane_truss().natural_frequencies()),
        "cantilever beam": np.asarray(systems.cantilever_beam().natural_frequencies()),
        "membrane": np.asarray(systems.membrane_frequencies()),
    }
    rep.lines.append(f"{'structure':<16} {'jaxvib':>10} {'paper':>10} {'diff':>9}")
    for name, printed in PRINTED.items():
        for c, p in zip(computed[name], printed, strict=True):
            # Within one unit of the last printed digit (4 decimals).
            chk = rep.add(Check(f"{name} {p}", float(c), p, 1e-4))
            flag = "" if chk.ok else "  <-- MISMATCH"
            rep.lines.append(f"{name:<16} {c:10.4f} {p:10.4f} {c - p:+9.1e}{flag}")
    # The membrane model's own eigenvalues must be the same six numbers (sorted).
    model_w = np.sort(np.asarray(systems.membrane().natural_frequencies()))
    for c, p in zip(model_w, np.sort(computed["membrane"]), strict=True):
        rep.add(Check(f"membrane model {p:.4f}", float(c), None, 1e-9, "rel", float(p)))
    return rep

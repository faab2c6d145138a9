"""Builders that expose their element parametrisation: chain, truss, shear building and a
finite-element Euler-Bernoulli beam."""

import numpy as np

from ..systems._common import nonnegative, positive
from ..systems._truss import _BARS, _DEFAULT_DASHPOTS, _NODES
from .assembled import ParametrisedModel


class _Entries:
    """Coordinate lists of unit element matrices, per kind (M, C, K)."""

    def __init__(self):
        self.lists = {k: ([], [], [], []) for k in ("M", "C", "K")}

    def add(self, kind: str, param: int, dofs, local: np.ndarray):
        """Scatter the local matrix (per unit parameter) onto `dofs`; negative DOFs are
        fixed (clamped) and dropped."""
        dofs = np.asarray(dofs)
        p, r, c, v = self.lists[kind]
        for a, da in enumerate(dofs):
            for b, db in enumerate(dofs):
                if da >= 0 and db >= 0 and local[a, b] != 0.0:
                    p.append(param)
                    r.append(da)
                    c.append(db)
                    v.append(local[a, b])

    def arrays(self):
        return {k: tuple(np.asarray(x) for x in lst) for k, lst in self.lists.items()}


_SPRING = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _line(n: int, m, k, c, B, what: str) -> ParametrisedModel:
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"`n` must be a positive integer number of {what}, got {n!r}.")
    m = positive(m, "m", (n,))
    k = positive(k, "k", (n,))
    c = nonnegative(c, "c", (n,))
    e = _Entries()
    for i in range(n):
        # Element i (0-based) joins DOF i-1 (the ground for i = 0) and DOF i.
        e.add("K", i, [i - 1, i], _SPRING)
        e.add("M", n + i, [i], np.ones((1, 1)))
        e.add("C", 2 * n + i, [i - 1, i], _SPRING)
    names = [f"k{i + 1}" for i in range(n)] + [f"m{i + 1}" for i in range(n)]
    names += [f"c{i + 1}" for i in range(n)]
    return ParametrisedModel(names, np.r_[k, m, c], e.arrays(), n, B=B)


def parametrised_chain(n: int = 8, m=100.0, k=36.0, c=45.0, *, B=None) -> ParametrisedModel:
    r"""The spring-mass-damper chain of Fig. 1 with its 3n element parameters.

    Parameters `k1..kn` (springs, N/m), `m1..mn` (masses, kg), `c1..cn` (dashpots, N s/m);
    spring and dashpot i join mass i-1 and mass i (i = 1 joins the wall). At the nominal
    values `model()` equals [`jaxvib.systems.spring_mass_chain`][] with the same arguments
    (the defaults give Table 1, column 1).
    """
    return _line(n, m, k, c, B, "masses")


def shear_building(n: int = 5, m=1.0e5, k=1.0e8, c=2.0e5, *, B=None) -> ParametrisedModel:
    r"""A shear building of n storeys: floor masses on massless columns, storey i joining
    floor i-1 and floor i (floor 0 is the ground).

    Parameters `k1..kn` (storey shear stiffnesses, N/m), `m1..mn` (floor masses, kg),
    `c1..cn` (storey dashpots, N s/m). The defaults (100 t floors, 100 MN/m storeys) give a
    first frequency of about 9 rad/s (1.4 Hz) for five storeys. Horizontal DOFs, floor 1 at
    the bottom; `B` defaults to a force on every floor (for ground shaking use
    `B = -M 1` with the ground acceleration as the force channel).
    """
    return _line(n, m, k, c, B, "storeys")


def _truss_local(i: int, j: int):
    d = _NODES[j] - _NODES[i]
    u = d / np.linalg.norm(d)
    ke = np.outer(u, u)
    return [2 * i, 2 * i + 1, 2 * j, 2 * j + 1], np.block([[ke, -ke], [-ke, ke]])


def parametrised_truss(m=100.0, k=36.0, dashpots=_DEFAULT_DASHPOTS, *, B=None):
    r"""The free-free plane truss of Fig. 2 (8 DOF) with its element parameters.

    Parameters `k1..k5` (bar axial stiffnesses EA/L, N/m), `m1..m8` (lumped masses per DOF,
    kg), `c1..c5` (axial bar dashpots, N s/m), bars in the order (1-2, 2-3, 3-4, 4-1, 1-3)
    as in [`jaxvib.systems.plane_truss`][], which `model()` equals at the nominal values.
    """
    m = positive(m, "m", (8,))
    k = positive(k, "k", (5,))
    c = nonnegative(dashpots, "dashpots", (5,))
    e = _Entries()
    for b, (i, j) in enumerate(_BARS):
        dofs, local = _truss_local(i, j)
        e.add("K", b, dofs, local)
        e.add("C", 13 + b, dofs, local)
    for d in range(8):
        e.add("M", 5 + d, [d], np.ones((1, 1)))
    names = [f"k{b + 1}" for b in range(5)] + [f"m{d + 1}" for d in range(8)]
    names += [f"c{b + 1}" for b in range(5)]
    return ParametrisedModel(names, np.r_[k, m, c], e.arrays(), 8, B=B)


def _beam_element(h: float):
    """Unit Euler-Bernoulli element matrices (EI = 1, m = 1) on (w_i, t_i, w_j, t_j)."""
    K = (
        np.array(
            [
                [12.0, 6 * h, -12.0, 6 * h],
                [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                [-12.0, -6 * h, 12.0, -6 * h],
                [6 * h, 2 * h * h, -6 * h, 4 * h * h],
            ]
        )
        / h**3
    )
    M = np.array(
        [
            [156.0, 22 * h, 54.0, -13 * h],
            [22 * h, 4 * h * h, 13 * h, -3 * h * h],
            [54.0, 13 * h, 156.0, -22 * h],
            [-13 * h, -3 * h * h, -22 * h, 4 * h * h],
        ]
    ) * (h / 420.0)
    return K, M


def fe_beam(
    n_elements: int = 20,
    *,
    m: float = 2.4,
    EI: float = 495.0,
    L: float = 3.0,
    zones: int | None = None,
    zeta1: float = 0.01,
    support: str = "clamped",
    B=None,
) -> ParametrisedModel:
    r"""A finite-element Euler-Bernoulli cantilever: the FE counterpart of
    [`jaxvib.systems.cantilever_beam`][] (Fig. 3; defaults m = 2.4 kg/m, EI = 495 N m^2,
    L = 3 m).

    `n_elements` equal Hermite-cubic elements (consistent mass), clamped at x = 0; DOFs
    $(w_1, \vartheta_1, \dots, w_N, \vartheta_N)$: transverse displacement (m) and rotation
    (rad) of nodes 1..N, node N at the tip, so n = 2N. Its natural frequencies converge
    from above to $\beta_i^2\sqrt{EI/(mL^4)}$ (Table 1, column 3) as N grows.

    **Parameters** per zone z = 1..`zones` (equal groups of consecutive elements, default
    one zone per element): `EI1..` (bending stiffness, N m^2), `m1..` (mass per length,
    kg/m), `c1..` (a stiffness-like damping coefficient, N m^2 s: $C_e = c\,K_e/EI$); the
    nominal c gives stiffness-proportional damping with ratio `zeta1` in the first mode
    (c = 2 zeta1 EI / omega_1, omega_1 from the continuous beam).

    `support="free"` gives the free-free beam instead (no support, as hung on soft
    cords in a modal test): nodes 0..N, DOFs $(w_0, \vartheta_0, \dots, w_N, \vartheta_N)$,
    n = 2(N + 1), two rigid-body modes (translation, rotation) with zero frequency, then
    the elastic ones converging to $(\beta L)^2 = 4.7300^2, 7.8532^2, \dots$ times
    $\sqrt{EI/(mL^4)}$; the nominal c then uses the first elastic frequency.

    `B` defaults to the identity (a force or moment on every DOF); rows are DOFs.
    """
    if not isinstance(n_elements, int | np.integer) or n_elements < 1:
        raise ValueError(f"`n_elements` must be a positive integer, got {n_elements!r}.")
    zones = n_elements if zones is None else zones
    if not isinstance(zones, int | np.integer) or zones < 1 or n_elements % zones:
        raise ValueError(
            f"`zones` must be a positive divisor of n_elements = {n_elements}, got {zones!r}."
        )
    m, EI, L = (float(positive(v, nm)) for v, nm in ((m, "m"), (EI, "EI"), (L, "L")))
    zeta1 = float(nonnegative(zeta1, "zeta1"))
    if support not in ("clamped", "free"):
        raise ValueError(f"`support` must be 'clamped' or 'free', got {support!r}.")
    free = support == "free"
    h = L / n_elements
    Ke, Me = _beam_element(h)
    per = n_elements // zones
    e = _Entries()
    for el in range(n_elements):
        z = el // per
        # Element el joins node el (clamped when el = 0) and node el + 1; node j >= 1 has
        # DOFs 2(j-1), 2(j-1)+1.
        dofs = [2 * el - 2, 2 * el - 1, 2 * el, 2 * el + 1]
        if free:  # node j has DOFs 2j, 2j + 1; nothing clamped
            dofs = [d + 2 for d in dofs]
        e.add("K", z, dofs, Ke)
        e.add("M", zones + z, dofs, Me)
        e.add("C", 2 * zones + z, dofs, Ke)
    beta1 = 4.730040744862704 if free else 1.8751040687119611
    omega1 = beta1**2 * np.sqrt(EI / (m * L**4))
    c = 2 * zeta1 * EI / omega1
    names = [f"EI{z + 1}" for z in range(zones)] + [f"m{z + 1}" for z in range(zones)]
    names += [f"c{z + 1}" for z in range(zones)]
    theta = np.r_[np.full(zones, EI), np.full(zones, m), np.full(zones, c)]
    return ParametrisedModel(names, theta, e.arrays(), 2 * (n_elements + free), B=B)

"""Which parameters a (column-scaled) Jacobian or regressor does not determine, by name."""

import jax.numpy as jnp
import numpy as np

from .. import _linalg

# A parameter whose share of the null space exceeds this is reported as not determined.
NULL_SHARE = 1e-2


def null_share(Zs, rcond):
    """For the column-scaled matrix Zs (rows x f): singular values, and for each column the
    squared weight it has in the numerical null space (0: determined, 1: free)."""
    rows, f = Zs.shape
    R = _linalg.qr_r(Zs)[:f] if rows > f else Zs
    _, s, Vt = _linalg.svd(R)
    if Vt.shape[0] < f:  # fewer rows than unknowns: pad with the missing null directions
        s = jnp.concatenate([s, jnp.zeros(f - Vt.shape[0])])
        Vt = _linalg.qr_complete(Vt.T)[0].T
    null = s <= rcond * s[0]
    return s, jnp.sum(jnp.where(null[:, None], Vt**2, 0.0), axis=0), Vt, null


def describe_null_space(names, s, Vt, null) -> list[str]:
    """Sentences naming the undetermined parameters: "k3 is not determined by the data"
    for a null direction on one parameter; "only a combination of m1, k1 is determined"
    when several share it (concrete arrays)."""
    Vt, null = np.asarray(Vt), np.asarray(null)
    single, out = set(), []
    for k in np.flatnonzero(null):
        v = np.abs(Vt[k])
        members = [names[i] for i in np.flatnonzero(v > 0.1 * v.max())]
        if len(members) == 1:
            single.add(members[0])
        else:
            out.append(
                f"Only a combination of {', '.join(members)} is determined; these parameters "
                "are not determined separately."
            )
    if single:
        ordered = [nm for nm in names if nm in single]
        verb = "is" if len(ordered) == 1 else "are"
        out.insert(0, f"{', '.join(ordered)} {verb} not determined by the data.")
    return out

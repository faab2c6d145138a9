"""Concrete (outside-jit) diagnosis of rank-deficient regressions: which DOFs, which
channels, and what to do."""

import numpy as np

from .._solution import RESULTS, failure


def _colnorm(X, axis=0):
    """Column 2-norms without overflow (data scaled by 1e155 square to inf)."""
    X = np.asarray(X, dtype=float)
    big = np.max(np.abs(X), axis=axis, keepdims=True) if X.size else np.ones((1,) * X.ndim)
    safe = np.where((big > 0) & np.isfinite(big), big, 1.0)
    return np.squeeze(np.sqrt(np.sum((X / safe) ** 2, axis=axis, keepdims=True)) * safe, axis)


def unexcited_dofs(rows, quantities=("x", "v", "a"), tol=1e-12) -> list[int]:
    """DOFs (0-based) whose measured response is identically zero."""
    norms = []
    for q in quantities:
        val = getattr(rows, q)
        if val is not None:
            norms.append(_colnorm(np.asarray(val) * np.sqrt(np.asarray(rows.w))[:, None]))
    if not norms:
        return []
    norms = np.asarray(norms)
    big = max(float(np.max(norms)), 1e-300) if np.all(np.isfinite(norms)) else 1.0
    total = np.sum(norms / big, axis=0)
    return [int(i) for i in np.flatnonzero(total <= tol * max(total.max(), 1e-300))]


def dependent_channels(F, w=None, tol=1e-8) -> list[tuple[int, int]]:
    """Pairs of force channels (0-based) with the same waveform up to scale."""
    F = np.asarray(F)
    if w is not None:
        F = F * np.sqrt(np.asarray(w))[:, None]
    nrm = _colnorm(F)
    pairs = []
    for i in range(F.shape[1]):
        for j in range(i + 1, F.shape[1]):
            if nrm[i] == 0 or nrm[j] == 0:
                continue
            c = abs(F[:, i] @ F[:, j]) / (nrm[i] * nrm[j])
            if c > 1 - tol:
                pairs.append((i, j))
    return pairs


def zero_channels(F) -> list[int]:
    F = np.asarray(F)
    return [int(i) for i in np.flatnonzero(_colnorm(F) == 0)]


def null_space_labels(Z, labels, rank: int, top: int = 6) -> list[str]:
    """Unknowns that the data leave undetermined (largest weights in the null space of the
    column-scaled regressor Z)."""
    Z = np.asarray(Z)
    nrm = _colnorm(Z)
    _, _, Vt = np.linalg.svd(Z / np.where(nrm > 0, nrm, 1.0), full_matrices=False)
    null = Vt[rank:]
    if null.size == 0:
        return []
    weight = np.sum(null**2, axis=0)
    order = np.argsort(weight)[::-1]
    return [labels[i] for i in order[:top] if weight[i] > 1e-6]


def _fmt_cond(c) -> str:
    c = float(c)
    return "infinite" if not c < 1e300 else f"{c:.3g}"


def fmt_dofs(dofs) -> str:
    dofs = [d + 1 for d in dofs]
    word = "DOF" if len(dofs) == 1 else "DOFs"
    return f"{word} {', '.join(str(d) for d in dofs)}"


def _inconsistency(st) -> str:
    parts = [f"Relative residual {float(st['relative_residual']):.3g}"]
    if np.isfinite(st["residual_ratio"]):
        parts.append(f"{float(st['residual_ratio']):.3g} times what the given noise explains")
    parts.append(
        f"largest residual autocorrelation {float(st['autocorrelation']):.3g} (white noise "
        "gives about 3/sqrt(samples))"
    )
    return ", ".join(parts) + "."


def _noise_floor(st, p: int) -> str:
    rs = float(st["relative_std"])
    text = (
        f"Judged against the noise, only {int(st['statistical_rank'])} of the {p} "
        f"directions of the regressor are determined (worst relative standard error "
        f"{'infinite' if not np.isfinite(rs) else f'{rs:.3g}'}, largest noise-to-signal "
        f"ratio {float(st['noise_to_signal']):.3g}"
    )
    lvl = float(st["noise_level"])
    if np.isfinite(lvl):
        text += f"; relative noise level estimated from the residual: {lvl:.3g}"
    return text + ")."


def _unexplained(st, dofs) -> str:
    eq = np.asarray(st["equation_residual"])
    vals = ", ".join(f"{float(eq[d]):.3g}" for d in dofs)
    one = len(dofs) == 1
    its, it = ("its", "it") if one else ("their", "them")
    return (
        f"The fit does not explain the equation of motion of {fmt_dofs(dofs)} (residual "
        f"{vals} relative to {its} right-hand side, above FitChecks.max_equation_residual; "
        "about 1 means noise that no regressor explains): no force reaches "
        f"{it} and no coupling moves {it}, or {its} sensors record only noise, so {its} "
        f"unknowns are fitted to noise. Put a force (or a working sensor) at "
        f"{'that DOF' if one else 'those DOFs'}, or drop {it} from the model."
    )


def explain_regression(
    solution,
    rows,
    Z,
    labels,
    who: str,
    *,
    needs_forces: int | None = None,
    noise_dead=(),
    unexplained=(),
) -> str:
    """The message of `identify(..., throw=True)` for the least-squares identifiers.

    `needs_forces`: the number of independent DOF force patterns the method needs (n for
    configuration space without known mass), or None. `noise_dead`: DOFs (0-based) whose
    measured response is at the given noise level. `unexplained`: DOFs (0-based) whose
    equation the fit does not explain (`FitChecks.max_equation_residual`).
    """
    code = failure(solution.result)
    st = {k: np.asarray(v) for k, v in solution.stats.items()}
    p = int(st["unknowns"])
    m = int(st["n_samples"])
    msg = [f"{who}: {RESULTS[code]}"]
    steady = getattr(rows, "steady", False)
    if code == RESULTS.not_enough_samples:
        if steady:
            # Each frequency gives a sine and a cosine row (times n for symmetric unknowns).
            per_row = max(1, Z.shape[0] // max(rows.m, 1))
            need = -(-p // (2 * per_row))
            msg.append(
                f"K = {m // 2} excitation frequencies give {m * per_row} equations (one sine "
                f"and one cosine row each) for {p} unknowns: use at least {need} frequencies."
            )
        else:
            per_sample = max(1, np.asarray(Z).shape[0] // max(rows.m, 1))
            need = -(-p // per_sample)
            msg.append(
                f"The regressor has {p} unknowns but only {m} samples give {m * per_sample} "
                f"equations: record at least {need} samples (a longer record or faster sampling)."
            )
        return " ".join(msg)
    if code == RESULTS.nonfinite_data:
        return " ".join(msg)
    if code == RESULTS.inconsistent_fit:
        return " ".join(msg + [_inconsistency(st)])
    noisy = code in (RESULTS.poorly_determined, RESULTS.noise_dominated) or (
        code == RESULTS.dependent_excitations
        and "statistical_rank" in st
        and int(st["rank"]) >= p
    )
    if code == RESULTS.poorly_determined and unexplained:
        msg.append(_unexplained(st, unexplained))
        if int(st["statistical_rank"]) >= p:
            # Every direction of the regressor is determined; only these DOFs' equations
            # are noise: the null-space diagnosis below does not apply.
            return " ".join(msg)
    if noisy:
        msg.append(_noise_floor(st, p))
        # The directions at the noise floor play the part of the null space below.
        st = dict(st)
        st["rank"] = np.asarray(min(int(st["statistical_rank"]), p - 1))
    F = None if rows.f is None else np.asarray(rows.f)
    steady_forces_ok = True
    if F is not None and steady:
        steady_forces_ok = _explain_steady_forces(F, rows.w, msg)
    elif F is not None:
        pairs = dependent_channels(F, rows.w)
        zeros = zero_channels(F)
        if pairs:
            desc = ", ".join(f"{i + 1} and {j + 1}" for i, j in pairs)
            msg.append(
                f"The excitations are not independent (same waveform on force channels {desc}); "
                "give each channel its own waveform or phase."
            )
        if zeros:
            msg.append(
                f"Force channels {', '.join(str(z + 1) for z in zeros)} are identically zero."
            )
    if "rank" in st and int(st["rank"]) < p and not noisy:
        msg.append(
            f"The regressor has rank {int(st['rank'])} < {p} "
            f"(condition number {_fmt_cond(st['condition_number'])}, {m} samples)."
        )
    if needs_forces is not None and F is not None:
        U = F @ np.asarray(rows.B).T
        s = np.linalg.svd(U / np.maximum(_colnorm(U), 1e-300), compute_uv=False)
        given = int(np.sum(s > 1e-10 * s[0])) if s.size and s[0] > 0 else 0
        if given < needs_forces:
            msg.append(
                f"Configuration space needs n = {needs_forces} independent force channels or "
                f"known_mass; {given} given."
            )
    dead = unexcited_dofs(rows)
    if noisy and noise_dead:
        dead = sorted(set(dead) | set(noise_dead))
    if dead:
        msg.append(
            f"{fmt_dofs(dead)} {'is' if len(dead) == 1 else 'are'} not excited: add excitations "
            "or sensors there."
        )
    if steady and steady_forces_ok and not dead and needs_forces is None and int(st["rank"]) < p:
        msg.append(
            f"The {0 if F is None else F.shape[1]} force channels do not reach every mode "
            "(each rigid-body mode and each repeated frequency needs its own force pattern; "
            "e.g. forces that exert no moment cannot identify a rigid rotation): add force "
            "channels or move them to other DOFs."
        )
    if int(st["rank"]) < p:
        nl = null_space_labels(Z, labels, int(st["rank"]))
        if nl:
            msg.append(f"Undetermined unknowns involve: {', '.join(nl)}.")
    return " ".join(msg)


def _explain_steady_forces(F, w, msg: list[str]) -> bool:
    """Messages on the force amplitude vectors S_k, C_k of harmonic steady-state rows (Eq. 22);
    False when they are dependent."""
    F = np.asarray(F) * np.sqrt(np.asarray(w))[:, None]
    r = F.shape[1]
    zeros = zero_channels(F)
    if zeros:
        msg.append(
            f"Force channels {', '.join(str(z + 1) for z in zeros)} have zero amplitude at "
            "every frequency."
        )
    nrm = _colnorm(F)
    s = np.linalg.svd(F / np.where(nrm > 0, nrm, 1.0)[None, :], compute_uv=False)
    rank = int(np.sum(s > 1e-10 * s[0])) if s.size and s[0] > 0 else 0
    if rank >= r:
        return True
    K = F.shape[0] // 2
    text = (
        f"The force amplitude vectors S_k, C_k of the K = {K} excitation frequencies span "
        f"only {rank} of the r = {r} force channel directions"
    )
    if rank <= 2 < r:
        text += (
            ": every frequency applies the same force pattern up to a phase (equal phases "
            "at every frequency, or a phase change shared by all channels)."
        )
    else:
        text += "."
    msg.append(
        text + " Vary the phases phi_ik of Eq. (22) nonlinearly across frequencies and "
        "channels, e.g. `S, C = jaxvib.harmonic_forces(K, r)`."
    )
    return False

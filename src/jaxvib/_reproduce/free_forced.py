"""Examples 1 and 2 of "Identification Using Free- and Forced-Response Data" (Eqs. 33-61)."""

import math

import jax.numpy as jnp
import numpy as np

from .. import systems
from .._excitation import BangBang, Impulse
from .._identify import FreeForced, identify
from .._modal import berman_update
from .._simulate import ZeroOrderHold, simulate
from ._report import Check, Report

BERMAN_M = [[96.67, 6.67], [6.67, 206.67]]
BERMAN_K_PRINTED = [[68.36, -32.52], [-32.52, 71.68]]
FFT_M_PRINTED = [[100.00, -0.8415e-4], [-0.8415e-4, 200.0]]
FFT_K_PRINTED = [[71.995, -35.997], [-35.997, 71.9996]]
EIGS_PRINTED = [-0.027406 + 0.545796j, -0.222593 + 2.578255j]

# dt = pi / 20 puts every switch of sign(sin 0.2 t) on a sample instant, so the exact
# zero-order-hold simulation reproduces the bang-bang force without approximation.
DT = math.pi / 20


def _digits(est, true, scale) -> float:
    # Correct digits relative to the entry, or to the matrix's largest entry for zeros.
    err = abs(est - true) / (abs(true) if true != 0 else scale)
    return 16.0 if err == 0 else min(16.0, -math.log10(err))


def _matrix_lines(rep, name, est, true, printed=None):
    est, true = np.asarray(est), np.asarray(true)
    for i in range(est.shape[0]):
        for j in range(est.shape[1]):
            p = "" if printed is None else f"{printed[i][j]:>12.6g}"
            d = f"{_digits(est[i, j], true[i, j], np.max(np.abs(true))):5.1f}"
            rep.lines.append(
                f"  {name}[{i + 1},{j + 1}] {est[i, j]:>18.10f} {true[i, j]:>10.4f} {p} {d}"
            )


def _rel(est, true) -> float:
    return float(np.linalg.norm(np.asarray(est) - np.asarray(true)) / np.linalg.norm(true))


def run() -> Report:
    rep = Report("Free and forced response: Examples 1 and 2 (Eqs. 33-61)")
    zoh = ZeroOrderHold()
    truth, prior = systems.example1(), systems.example1_prior()

    # --- Example 1: Berman's update with the true modes as measurements ---------------
    w, E = truth.modes()
    upd = berman_update(prior.M, E, w)
    rep.lines.append("Example 1, Berman's update (Eq. 38) from M_A = diag(90, 220):")
    rep.lines.append(f"  {'entry':<7} {'jaxvib':>10} {'paper':>8}")
    for i in range(2):
        for j in range(2):
            m = float(upd.model.M[i, j])
            rep.add(Check(f"Berman M[{i + 1},{j + 1}]", m, BERMAN_M[i][j], 0.005))
            rep.lines.append(f"  M[{i + 1},{j + 1}]  {m:10.4f} {BERMAN_M[i][j]:8.2f}")
    # Independent reference for K: numpy's eigenvectors, normalised to the updated M.
    Mb = np.asarray(upd.model.M)
    w2, V = np.linalg.eig(np.linalg.solve(np.asarray(truth.M), np.asarray(truth.K)))
    V = V / np.sqrt(np.diag(V.T @ Mb @ V))[None, :]
    K_ref = Mb @ V @ np.diag(w2) @ V.T @ Mb
    for i in range(2):
        for j in range(2):
            k = float(upd.model.K[i, j])
            rep.add(Check(f"Berman K[{i + 1},{j + 1}]", k, None, 1e-10, "rel", float(K_ref[i, j])))
            rep.lines.append(
                f"  K[{i + 1},{j + 1}]  {k:10.4f} {BERMAN_K_PRINTED[i][j]:8.2f}"
                f"  (K = M E [w^2] E^T M: {K_ref[i, j]:.4f})"
            )
    w2_printed = float(np.min(np.linalg.eigvals(np.linalg.solve(Mb, BERMAN_K_PRINTED)).real))
    rep.lines.append(
        f"  The printed K implies omega_1^2 = {w2_printed:.6f}, not the measured "
        f"{float(w[0]) ** 2:.6f} ({100 * (1 - w2_printed / float(w[0]) ** 2):.2f}% low): an "
        "arithmetic slip in the paper; every K satisfying Eq. (34b) with square E is the one "
        "above. Neither M nor K is the true one (the update is not unique)."
    )
    rep.add(Check("printed Berman K: omega_1^2", w2_printed, None, 1e-5, "abs", 0.226303))

    # --- Example 1: free + forced, Gauss-Newton and FFT-only --------------------------
    J = jnp.array([0.0, 1.0])
    force = BangBang(jnp.array([0.1, 0.0]), 0.2)
    ts = jnp.arange(401) * DT
    free = simulate(truth, Impulse(J), ts, simulator=zoh)
    forced = simulate(truth, force, ts, simulator=zoh)
    gn = identify((free, forced), FreeForced(damped=False, known_mass=prior.M))
    ts_long = jnp.arange(3820) * DT  # 600 s: the FFT needs a long record
    free_l = simulate(truth, Impulse(J), ts_long, simulator=zoh)
    forced_l = simulate(truth, force, ts_long, simulator=zoh)
    fft = identify((free_l, forced_l), FreeForced(damped=False, known_mass=prior.M, estimate="fft"))
    rep.lines.append("")
    rep.lines.append(
        "Example 1, free (impulse on mass 2) + forced (0.1 sign(sin 0.2 t) on mass 1), undamped:"
    )
    rep.lines.append(
        f"  {'entry':<7} {'jaxvib':>18} {'true':>10} {'paper':>12} digits (zero entries: "
        "relative to the largest entry)"
    )
    rep.lines.append("  Gauss-Newton fit (63 s record; the paper: 'exactly, to eight digits'):")
    _matrix_lines(rep, "M", gn.model.M, truth.M)
    _matrix_lines(rep, "K", gn.model.K, truth.K)
    for nm in ("M", "K"):
        rep.add(
            Check(
                f"Ex.1 Gauss-Newton {nm} rel. error",
                _rel(getattr(gn.model, nm), getattr(truth, nm)),
                None,
                1e-8,
                "abs",
                0.0,
            )
        )
    rep.lines.append(
        "  FFT-only estimate (600 s record, Hann window, parabolic peak interpolation):"
    )
    _matrix_lines(rep, "M", fft.model.M, truth.M, FFT_M_PRINTED)
    _matrix_lines(rep, "K", fft.model.K, truth.K, FFT_K_PRINTED)
    rep.lines.append(
        "  The paper's truncated-Fourier-transform digits (M[1,2] = -0.8415e-4) depend on its "
        "unstated record and transform; only their size is checkable: both are within 1e-4 "
        "relative of the truth, where Gauss-Newton is exact."
    )
    for nm in ("M", "K"):
        rep.add(
            Check(
                f"Ex.1 FFT-only {nm} rel. error",
                _rel(getattr(fft.model, nm), getattr(truth, nm)),
                None,
                1e-4,
                "abs",
                0.0,
            )
        )
    paper_err = _rel(np.array(FFT_K_PRINTED), truth.K)
    rep.lines.append(
        f"  relative error: FFT-only M {_rel(fft.model.M, truth.M):.2e}, K "
        f"{_rel(fft.model.K, truth.K):.2e} (paper's printed FFT K: {paper_err:.2e})"
    )

    # --- Example 2: damped ----------------------------------------------------------
    m2 = systems.example2()
    free2 = simulate(m2, Impulse(J), ts, simulator=zoh)
    forced2 = simulate(m2, force, ts, simulator=zoh)
    sol = identify((free2, forced2), FreeForced())
    sol_imp = identify(free2, FreeForced(impulse=J))
    lam = np.asarray(sol.stats["eigenvalues"])[1::2]  # one per conjugate pair
    rep.lines.append("")
    rep.lines.append("Example 2 (M = diag(1, 2)), eigenvalues from the Gauss-Newton fit:")
    for i, p in enumerate(EIGS_PRINTED):
        rep.lines.append(
            f"  lambda_{2 - i} = {lam[i].real:.6f} +- j{lam[i].imag:.6f}   paper {p.real:.6f} +- j{p.imag:.6f}"
        )
        rep.add(Check(f"Ex.2 Re lambda_{2 - i}", float(lam[i].real), p.real, 1e-5))
        rep.add(Check(f"Ex.2 Im lambda_{2 - i}", float(lam[i].imag), p.imag, 1e-5))
    rep.lines.append(
        "Example 2, M, C, K from the free response (impulse on mass 2) and the forced "
        "response (0.1 sign(sin 0.2 t) on mass 1); the paper: 'identified exactly (eight digits)':"
    )
    rep.lines.append(f"  {'entry':<7} {'jaxvib':>18} {'true':>10} {'':>12} digits")
    digs = []
    for nm in ("M", "C", "K"):
        _matrix_lines(rep, nm, getattr(sol.model, nm), getattr(m2, nm))
        est, true = np.asarray(getattr(sol.model, nm)), np.asarray(getattr(m2, nm))
        scale = float(np.max(np.abs(true)))
        dig = min(_digits(est[i, j], true[i, j], scale) for i in range(2) for j in range(2))
        digs.append(dig)
        # One-sided: min(digits, 8) equals 8 exactly when at least eight digits are right.
        rep.add(Check(f"Ex.2 {nm}: >= 8 correct digits", min(dig, 8.0), None, 0.0, "abs", 8.0))
        rep.add(Check(f"Ex.2 {nm} rel. error", _rel(est, true), None, 1e-8, "abs", 0.0))
        rep.add(
            Check(
                f"Ex.2 {nm} rel. error (impulse scale)",
                _rel(getattr(sol_imp.model, nm), true),
                None,
                1e-8,
                "abs",
                0.0,
            )
        )
    rep.lines.append(
        f"  fewest correct digits in any entry: {min(digs):.1f} (check: >= 8); scaling by "
        "the known impulse alone gives the same to "
        f"{max(_rel(getattr(sol_imp.model, n), getattr(m2, n)) for n in 'MCK'):.1e}."
    )
    return rep

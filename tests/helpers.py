"""Shared registries and tolerances: add one line here to grow a test matrix."""

import jax.numpy as jnp
import numpy as np

import jaxvib as jv

# The paper's "identified exactly (eight digits)".
EIGHT_DIGITS = 1e-8


def rel_err(estimate, truth) -> float:
    """Relative Frobenius error ||estimate - truth|| / ||truth||."""
    e, t = np.asarray(estimate), np.asarray(truth)
    return float(np.linalg.norm(e - t) / np.linalg.norm(t))


def matrix_errors(model, truth) -> dict[str, float]:
    """Relative errors of M, C, K of an identified StructuralModel."""
    return {nm: rel_err(getattr(model, nm), getattr(truth, nm)) for nm in ("M", "C", "K")}


def state_space_errors(model, truth) -> dict[str, float]:
    """Relative errors of M^-1 K, M^-1 C, D1 of an identified StateSpaceModel."""
    ref = jv.StateSpaceModel.from_structural(truth)
    return {nm: rel_err(getattr(model, nm), getattr(ref, nm)) for nm in ("MinvK", "MinvC", "D1")}


STRUCTURES = {
    "spring_mass_chain": jv.systems.spring_mass_chain,
    "plane_truss": jv.systems.plane_truss,
    "cantilever_beam": jv.systems.cantilever_beam,
    "membrane": jv.systems.membrane,
    "example1": jv.systems.example1,
    "example2": jv.systems.example2,
}


def rich_excitations(model, kind: str, seed: int = 0):
    """An excitation of the given kind with independent waveforms on every channel, scaled
    to the model's frequency band: harmonic, bang_bang, swept_sine or multisine."""
    rng = np.random.default_rng(seed)
    r = model.r
    w = np.asarray(model.natural_frequencies())
    wmax = float(w[-1])
    phases = rng.uniform(0, 2 * np.pi, r)
    if kind == "harmonic":
        return jv.Harmonic(jnp.ones(r), np.linspace(0.3, 1.2, r) * wmax, phases)
    if kind == "bang_bang":
        return jv.BangBang(jnp.ones(r), np.linspace(0.2, 0.9, r) * wmax, phases)
    if kind == "swept_sine":
        return jv.SweptSine(
            jnp.ones(r), rng.uniform(0.05, 0.3, r) * wmax, rng.uniform(1.1, 1.6, r) * wmax,
            60.0 * 2 * np.pi / float(w[w > 1e-6][0]), phases,
        )
    if kind == "multisine":
        L = 12
        return jv.Multisine(
            rng.normal(size=(r, L)), np.linspace(0.05, 1.3, L) * wmax,
            rng.uniform(0, 2 * np.pi, (r, L)),
        )
    raise KeyError(kind)


EXCITATION_KINDS = ("harmonic", "bang_bang", "swept_sine", "multisine")


# --- transient identification (issue 3) -------------------------------------------------
import equinox as _eqx  # noqa: E402


@_eqx.filter_jit
def simulate_zoh(model, excitation, ts):
    """Noise-free record by the exact zero-order-hold simulator, compiled once per shape
    and excitation type (so a test matrix over models of one size compiles once)."""
    return jv.simulate(model, excitation, ts, method=jv.ZeroOrderHold())


def with_forces(model, dofs):
    """The same structure driven only at `dofs` (0-based): B = I[:, dofs]."""
    return jv.StructuralModel(
        M=model.M, C=model.C, K=model.K, B=np.eye(model.n)[:, list(dofs)], check=False
    )


# Sample grids per structure: (duration s, samples), a few periods of the slowest mode and
# several samples per period of the fastest.
GRIDS = {
    "spring_mass_chain": jnp.linspace(0.0, 100.0, 1001),
    "plane_truss": jnp.linspace(0.0, 100.0, 1001),
    "cantilever_beam": jnp.linspace(0.0, 1.0, 1001),
    "membrane": jnp.linspace(0.0, 10.0, 1001),
}


def drive_only(model, excitation, ts, dofs):
    """Record of `model` forced only at `dofs`, simulated with all n channels (the others
    silenced) so that every force placement reuses one compiled simulation; the returned
    record has just the active channels, f (m, len(dofs)) and B = I[:, dofs]."""
    mask = np.zeros(model.n)
    mask[list(dofs)] = 1.0
    if isinstance(excitation, jv.Multisine):
        silenced = jv.Multisine(
            excitation.amplitudes * mask[:, None], excitation.omegas, excitation.phases
        )
    else:
        silenced = _eqx.tree_at(lambda e: e.amplitudes, excitation, excitation.amplitudes * mask)
    rec = simulate_zoh(model, silenced, ts)
    idx = np.asarray(list(dofs))
    return jv.TimeRecord(rec.t, rec.x, rec.v, rec.a, rec.f[:, idx], np.asarray(rec.B)[:, idx])

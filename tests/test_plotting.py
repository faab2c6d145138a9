"""jaxvib.plotting draws jaxvib objects on given or new axes (Agg backend, no display)."""

import numpy as np
import pytest

import jaxvib as jv

matplotlib = pytest.importorskip(
    "matplotlib", reason="jaxvib.plotting needs matplotlib (the `plot` extra)"
)
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from jaxvib import plotting  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def small_record():
    t = np.linspace(0.0, 1.0, 11)
    x = np.stack([np.sin(t), np.cos(t)], axis=1)
    return jv.TimeRecord(t=t, x=x, a=-x, f=np.sin(t)[:, None], B=np.array([[1.0], [0.0]]))


def test_plot_record_draws_each_channel():
    ax = plotting.plot_record(small_record(), "x")
    assert len(ax.lines) == 2
    np.testing.assert_allclose(ax.lines[1].get_ydata(), np.cos(np.linspace(0, 1, 11)))
    assert ax.get_xlabel() == "t (s)" and ax.get_ylabel() == "displacement"
    _, given = plt.subplots()
    assert plotting.plot_record(small_record(), "f", ax=given) is given
    assert len(given.lines) == 1
    with pytest.raises(ValueError, match="no `v`"):
        plotting.plot_record(small_record(), "v")
    with pytest.raises(ValueError, match="`quantity` must be one of"):
        plotting.plot_record(small_record(), "q")
    with pytest.raises(TypeError, match="TimeRecord"):
        plotting.plot_record(np.zeros(3))


def test_plot_modes_one_line_per_mode_with_unit_peak():
    model = jv.systems.spring_mass_chain()
    ax = plotting.plot_modes(model)
    shapes = [line for line in ax.lines if len(line.get_xdata()) == 8]
    assert len(shapes) == 8
    for line in shapes:
        assert np.max(np.abs(line.get_ydata())) == pytest.approx(1.0)
    assert "0.1107" in ax.get_legend().get_texts()[0].get_text()
    assert len(plotting.plot_modes(model, modes=[0, 1]).lines) == 2 + 1  # + the zero line


def test_plot_eigenvalues_takes_models_and_arrays():
    model = jv.systems.example2()
    lam = np.asarray(model.eigenvalues())
    ax = plotting.plot_eigenvalues(model, lam * 1.01, labels=["true", "shifted"])
    assert len(ax.collections) == 2
    np.testing.assert_allclose(ax.collections[0].get_offsets()[:, 0], lam.real)
    np.testing.assert_allclose(ax.collections[0].get_offsets()[:, 1], lam.imag)
    ss = jv.StateSpaceModel.from_structural(model)
    assert len(plotting.plot_eigenvalues(ss).collections) == 1
    with pytest.raises(ValueError, match="`labels` must name each"):
        plotting.plot_eigenvalues(model, labels=["a", "b"])
    with pytest.raises(ValueError, match="at least one"):
        plotting.plot_eigenvalues()


def test_plot_frf_is_the_receptance_magnitude():
    model = jv.systems.example2()
    w = np.linspace(0.1, 5.0, 50)
    ax = plotting.plot_frf(model, w, dof=1, channel=0)
    H = np.asarray(jv.frequency_response(model, w))[:, 1, 0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), np.abs(H))
    assert ax.get_xscale() == "log"
    with pytest.raises(ValueError, match="positive"):
        plotting.plot_frf(model, [0.0, 1.0])
    with pytest.raises(ValueError, match="`dof` must be in"):
        plotting.plot_frf(model, w, dof=2)


def test_only_the_plotting_package_imports_matplotlib():
    # Static check of the rule "numerics never import matplotlib" (and plotting only
    # lazily, inside functions): no module-level matplotlib import anywhere in jaxvib.
    import ast
    import pathlib

    root = pathlib.Path(jv.__file__).parent
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            if any(n.split(".")[0] == "matplotlib" for n in names):
                assert "plotting" in path.parts, f"{path} imports matplotlib"
                assert node not in tree.body, f"{path} imports matplotlib at module level"


def test_plot_stabilisation_and_frf_overlay():
    import jax.numpy as jnp

    model = jv.systems.spring_mass_chain(2, c=1.0, B=np.array([[0.0], [1.0]]))
    ts = jnp.arange(1024) * 0.5
    exc = jv.Sampled(ts, np.random.default_rng(0).normal(size=(1024, 1)), interpolation="zoh")
    rec = jv.simulate(model, exc, ts, simulator=jv.ZeroOrderHold())
    rec = jv.TimeRecord(t=rec.t, a=rec.a, f=rec.f, B=rec.B)
    d = jv.stabilisation_diagram(rec, [2, 4, 6, 8])
    ax = plotting.plot_stabilisation(d)
    assert len(ax.lines) >= 3 + d.frequencies.shape[0]
    est = jv.frf_estimate(rec, nperseg=256)
    sol = jv.identify(rec, jv.Subspace(physical=False))
    ax = plotting.plot_frf_overlay(est, sol.model, output=1)
    assert [ln.get_label() for ln in ax.lines] == ["H1", "H2", "identified model"]
    with pytest.raises(ValueError, match="output"):
        plotting.plot_frf_overlay(est, output=5)

"""Reports, the model display, the model base class and compare()."""

import jax.numpy as jnp
import numpy as np
import pytest

import nlid
from nlid.core._model_base import IdentifiedModel
from nlid.core._report import build_report, format_summary


class FirstOrder(IdentifiedModel):
    """y(k) = x(k), x(k+1) = a x(k) + b u(k): a tiny output-error model for the tests."""

    def __init__(self, a, b, Ts=0.1):
        self._init_metadata(Ts=Ts, nx=1, nu=1, ny=1, input_names=["u"], output_names=["y"],
                            name="first order")
        self.a, self.b = a, b

    def simulate(self, data_or_u, x0=None, *, return_states=False):
        outs = []
        for u in self._input_records(data_or_u):
            x = 0.0 if x0 is None else float(x0)
            y = np.empty((u.shape[0], 1))
            for k in range(u.shape[0]):
                y[k, 0] = x
                x = self.a * x + self.b * u[k, 0]
            outs.append(y)
        return self._output_data(outs, data_or_u)

    def state_space(self, **kw):
        return nlid.StateSpaceForm(lambda x, u: self.a * x + self.b * u, lambda x, u: x, nx=1,
                                   Q=0.0, R=1.0, Ts=self.Ts)

    def _summary_header(self):
        return ["First-order model"]


def make_data(n=200, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=n)
    m = FirstOrder(0.9, 0.5)
    y = m.simulate(u.reshape(-1, 1)).y
    return nlid.IOData(y, u, 0.1, output_names="y", input_names="u", name="test data"), m


def test_build_report_values():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(300, 1))
    e = rng.normal(size=(300, 1)) * 0.1
    rep = build_report([y], [y - e], n_params=7, method="TEST", search="lm", focus="simulation",
                       iterations=3, n_fev=9, termination="done", elapsed_s=0.5)
    assert rep.mse == pytest.approx(float(np.mean(e**2)))
    assert rep.fpe == pytest.approx(nlid.fpe(e, 7))
    np.testing.assert_allclose(rep.fit_percent, nlid.fit_percent(y, y - e))
    np.testing.assert_allclose(rep.noise_variance, e.T @ e / (300 - 7))
    text = format_summary(["Header"], rep)
    assert "Fit to estimation data:" in text and "(simulation focus)" in text
    assert "FPE:" in text and "MSE:" in text


def test_model_base_and_compare():
    data, m = make_data()
    res = nlid.compare(data, m, FirstOrder(0.8, 0.5))
    assert res.fits["first order"][0, 0] == pytest.approx(100.0)
    assert res.fits["first order (2)"][0, 0] < 100.0
    fig = res.plot()
    assert len(fig.axes) == 1
    assert "first order" in repr(res)
    # OE models: k-step prediction equals simulation
    np.testing.assert_array_equal(m.predict(data, horizon=5).y, m.simulate(data).y)
    assert "Not estimated" in str(m)


def test_model_base_bad_input():
    data, m = make_data()
    other = nlid.IOData(data.y, data.u, 0.1, output_names="y", input_names="torque")
    with pytest.raises(ValueError, match="input names"):
        m.simulate(other)
    with pytest.raises(ValueError, match="Ts"):
        m.simulate(nlid.IOData(data.y, data.u, 0.2, output_names="y", input_names="u"))
    with pytest.raises(ValueError, match="horizon"):
        m.predict(data, horizon=0)
    with pytest.raises(ValueError, match="shape"):
        m.simulate(np.ones((10, 2)))
    with pytest.raises(ValueError, match="at least one model"):
        nlid.compare(data)


def test_mlp_sizes_and_init():
    mlp = nlid.MLP([14], "sigmoid").build(15, 14, key=5)
    assert mlp.n_params == 434  # the MathWorks example's state network
    out = nlid.MLP([1], "sigmoid", weights_init="ones").build(14, 1, key=0)
    assert out.n_params == 17
    np.testing.assert_allclose(out.weights[0], 1.0)
    z = jnp.arange(14.0) / 14
    expected = 1.0 / (1.0 + np.exp(-np.sum(z))) * 1.0
    assert float(out(z)[0]) == pytest.approx(expected)
    with pytest.raises(ValueError, match="activation"):
        nlid.MLP([3], "gelu-ish")
    with pytest.raises(ValueError, match="key"):
        nlid.MLP([3]).build(2, 1, key=None)


def test_statespace_form_checks():
    f = lambda x, u: 0.9 * x  # noqa: E731
    h = lambda x, u: x[:1]  # noqa: E731
    ss = nlid.StateSpaceForm(f, h, nx=2, Q=np.eye(2), R=1.0, Ts=0.1)
    assert ss.ny == 1 and ss.S is None
    with pytest.raises(ValueError, match="'R'"):
        nlid.StateSpaceForm(f, h, nx=2, Q=np.eye(2), R=-1.0)
    with pytest.raises(ValueError, match="'Q'"):
        nlid.StateSpaceForm(f, h, nx=2, Q=np.ones((3, 3)), R=1.0)
    with pytest.raises(ValueError, match="'f' must return"):
        nlid.StateSpaceForm(lambda x, u: x[:1], h, nx=2, Q=np.eye(2), R=1.0)
    with pytest.raises(ValueError, match=r"\[\[Q, S\]"):
        nlid.StateSpaceForm(f, h, nx=2, Q=np.eye(2) * 0.01, R=1.0, S=[[1.0], [0.0]])
    ss = nlid.StateSpaceForm(f, h, nx=2, Q=np.diag([1.0, 0.0]), R=1.0, S=[[1.0], [0.0]])
    assert ss.S.shape == (2, 1)


def test_summary_labels_the_multi_output_fpe_as_a_determinant():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(200, 2))
    e = rng.normal(size=(200, 2)) * np.array([0.1, 0.3])
    rep = build_report([y], [y - e], n_params=4, method="TEST", search="lm", focus="simulation",
                       iterations=1, n_fev=2, termination="done", elapsed_s=0.1)
    text = format_summary(["Header"], rep)
    assert f"FPE: {nlid.fpe(e, 4):.4g} (determinant of the 2x2 error covariance" in text
    assert f"MSE: {np.sum(e**2) / 200:.4g} (summed over the 2 outputs)" in text
    var = np.diag(e.T @ e / (200 - 2))
    assert f"noise variance per output: [{var[0]:.4g} {var[1]:.4g}]" in text
    single = build_report([y[:, :1]], [y[:, :1] - e[:, :1]], n_params=4, method="TEST",
                          search="lm", focus="", iterations=1, n_fev=2, termination="done",
                          elapsed_s=0.1)
    assert "determinant" not in format_summary(["Header"], single)


@pytest.mark.parametrize("ny, shape", [(1, (1, 1)), (4, (4, 1)), (6, (3, 2)), (15, (5, 3))])
def test_compare_plot_of_many_outputs_is_a_grid(ny, shape):
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    d = nlid.IOData(rng.normal(size=(50, ny)), rng.normal(size=50), 0.1)
    model_out = d.with_records(d.y * 0.9, d.u)
    fits = {"m": np.full((1, ny), 90.0)}
    fig = nlid.CompareResult(d, fits, {"m": model_out}, np.inf).plot()
    try:
        axes = fig.axes
        assert len(axes) == ny
        rows, cols = shape
        spans = {ax.get_subplotspec().get_geometry()[:2] for ax in axes}
        assert spans == {(rows, cols)}
        width, height = fig.get_size_inches()
        assert height <= 10.0 and (cols == 1 or width == 5.0 * cols)
        # every column has the time label and tick labels on its lowest axis, and only there
        labelled = [i for i, ax in enumerate(axes) if ax.get_xlabel() == "Time (seconds)"]
        assert labelled == [max(i for i in range(ny) if i % cols == c) for c in range(cols)]
        assert all(axes[i].xaxis.get_tick_params()["labelbottom"] for i in labelled)
        assert [ax.get_ylabel() for ax in axes] == d.output_names
    finally:
        plt.close(fig)

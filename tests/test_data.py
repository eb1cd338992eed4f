"""IOData: construction, validation, experiments, slicing, selection, transforms, repr, plot."""

from __future__ import annotations

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest

import nlid
from nlid import IOData, Normalizer, merge


def _two_channel(N: int = 40, seed: int = 0, **kw: object) -> IOData:
    rng = np.random.default_rng(seed)
    meta = dict(output_names=["p", "q"], input_names=["F"], output_units=["m", "V"],
                input_units=["N"])
    meta.update(kw)
    return IOData(rng.normal(size=(N, 2)), rng.normal(size=(N, 1)), 0.5, **meta)  # type: ignore


# --------------------------------------------------------------------------- construction
def test_shapes_defaults_and_copies() -> None:
    y = np.arange(10.0)
    u = np.ones((10, 2), dtype=np.float32)
    d = IOData(y, u, 0.1)
    assert d.y.shape == (10, 1) and d.u.shape == (10, 2)
    assert d.y.dtype == np.float64 and d.u.dtype == np.float64
    assert (d.N, d.ny, d.nu, d.n_experiments, d.n_samples, len(d)) == (10, 1, 2, 1, 10, 10)
    assert d.output_names == ["y1"] and d.input_names == ["u1", "u2"]
    assert d.output_units == [""] and d.input_units == ["", ""]
    assert d.name == "" and d.experiment_names == ["Exp1"] and d.score_from == 0
    assert d.Ts == 0.1 and d.tstart == 0.0
    y[0] = 99.0  # the object holds its own copy
    assert d.y[0, 0] == 0.0
    np.testing.assert_allclose(d.time, 0.1 * np.arange(10))
    assert isinstance(d.ys, list) and isinstance(d.us, list) and len(d.ys) == 1


def test_time_series_and_jax_and_nested_lists() -> None:
    d = IOData(jnp.arange(5.0), Ts=2.0, tstart=10.0)
    assert d.nu == 0 and d.u.shape == (5, 0) and d.input_names == []
    np.testing.assert_allclose(d.time, [10, 12, 14, 16, 18])
    # A plain nested list of numbers is one (N, n) record, not several experiments.
    n = IOData([[1, 2], [3, 4], [5, 6]], [1.0, 2.0, 3.0])
    assert n.n_experiments == 1 and n.y.shape == (3, 2) and n.u.shape == (3, 1)
    # A tuple of equally long 1-D arrays is one record with one channel per array.
    t = IOData((np.zeros(4), np.ones(4)))
    assert t.n_experiments == 1 and t.ny == 2
    # A list of arrays is several experiments.
    e = IOData([np.zeros(4), np.ones(6)], [np.zeros(4), np.ones(6)])
    assert e.n_experiments == 2 and e.N == [4, 6]


def test_multi_experiment_attributes() -> None:
    d = IOData([np.zeros((3, 1)), np.ones((5, 1))], [np.zeros((3, 2)), np.ones((5, 2))], 0.5,
               tstart=[0.0, 100.0], experiment_names=["a", "b"])
    assert isinstance(d.y, list) and len(d.y) == 2
    assert d.N == [3, 5] and d.n_samples == 8 and d.tstart == [0.0, 100.0]
    np.testing.assert_allclose(d.time[1], 100.0 + 0.5 * np.arange(5))
    assert d.experiment("b").tstart == 100.0


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        (dict(y=np.zeros(10), u=np.zeros(9)), ValueError, "same number of samples.*10 and 9"),
        (dict(y=[np.zeros(3), np.zeros(4)], u=[np.zeros(3)]), ValueError, "one record per"),
        (dict(y=[np.zeros(3), np.zeros(4)], u=[np.zeros(3), np.zeros(5)]), ValueError,
         "in experiment 1"),
        (dict(y=[np.zeros((3, 1)), np.zeros((3, 2))]), ValueError, "same channels"),
        (dict(y=np.zeros(3), Ts=0.0), ValueError, "'Ts' must be a finite positive"),
        (dict(y=np.zeros(3), Ts=-1.0), ValueError, "'Ts' must be a finite positive"),
        (dict(y=np.zeros(3), Ts=np.nan), ValueError, "'Ts'"),
        (dict(y=np.zeros(3), Ts="fast"), TypeError, "'Ts' must be a real number"),
        (dict(y=np.zeros((3, 2)), output_names=["a"]), ValueError, "'output_names' must name 2"),
        (dict(y=np.zeros((3, 2)), output_names=["a", "a"]), ValueError, "distinct"),
        (dict(y=np.zeros(3), u=np.zeros(3), output_names="x", input_names="x"), ValueError,
         "must differ"),
        (dict(y=np.zeros(3), output_units=["m", "s"]), ValueError, "'output_units' must give 1"),
        (dict(y=np.zeros(3), u=np.zeros(3), input_units=[]), ValueError, "'input_units'"),
        (dict(y=np.zeros(0)), ValueError, "holds no samples"),
        (dict(y=np.zeros((2, 2, 2))), ValueError, "'y' must be"),
        (dict(y=["a", "b"]), TypeError, "'y' must be numeric"),
        (dict(y=np.zeros(3), tstart=np.inf), ValueError, "'tstart' must be finite"),
        (dict(y=np.zeros(3), tstart=[0.0, 1.0]), ValueError, "'tstart' must be a number or one"),
        (dict(y=[np.zeros(3)] * 2, experiment_names=["a"]), ValueError, "'experiment_names'"),
        (dict(y=np.zeros(3), score_from=-1), ValueError, "'score_from'"),
        (dict(y=np.zeros(3), score_from=2.5), ValueError, "'score_from'"),
        (dict(y=np.zeros(3), missing="ignore"), ValueError, "'missing' must be"),
    ],
)
def test_bad_input(kwargs: dict, err: type, match: str) -> None:
    with pytest.raises(err, match=match):
        IOData(**kwargs)


# --------------------------------------------------------------------------- missing samples
def test_nonfinite_raise_lists_positions() -> None:
    y = np.zeros((6, 2))
    y[2, 1] = np.nan
    y[4, 0] = np.inf
    msg = r"'y' holds 2 non-finite value\(s\) at \(2, 1\), \(4, 0\)"
    with pytest.raises(ValueError, match=msg):
        IOData(y)
    u = np.zeros(6)
    u[5] = -np.inf
    with pytest.raises(ValueError, match=r"'u' holds 1 non-finite value\(s\) at \(5, 0\)"):
        IOData(np.zeros(6), u)
    with pytest.raises(ValueError, match=r"'y\[1\]' holds"):
        IOData([np.zeros(3), np.array([0.0, np.nan, 1.0])])


def test_missing_keep_interpolate_drop() -> None:
    y = np.array([[0.0, 10.0], [np.nan, 11.0], [2.0, np.nan], [3.0, 13.0], [np.nan, 14.0]])
    u = np.array([1.0, 2.0, np.nan, 4.0, 5.0])
    keep = IOData(y, np.arange(5.0), missing="keep")
    assert np.isnan(keep.y[1, 0])
    with pytest.raises(ValueError, match="missing inputs cannot be kept"):
        IOData(y, u, missing="keep")
    filled = IOData(y, u, missing="interpolate")
    # Linear in time per channel; at the end the last finite value is held (np.interp).
    np.testing.assert_allclose(filled.y[:, 0], [0, 1, 2, 3, 3])
    np.testing.assert_allclose(filled.y[:, 1], [10, 11, 12, 13, 14])
    np.testing.assert_allclose(filled.u[:, 0], [1, 2, 3, 4, 5])
    dropped = IOData(y, u, missing="drop")
    np.testing.assert_allclose(dropped.y, [[0, 10], [3, 13]])
    np.testing.assert_allclose(dropped.u[:, 0], [1, 4])
    with pytest.raises(ValueError, match="channel 0 has no finite sample"):
        IOData(np.array([[np.nan], [np.nan]]), missing="interpolate")
    with pytest.raises(ValueError, match="no finite sample left"):
        IOData(np.array([np.nan, np.nan]), missing="drop")
    # Slicing data that keeps NaN keeps working (the NaN is carried along).
    assert np.isnan(keep[1:3].y[0, 0])


# --------------------------------------------------------------------------- slicing
def test_sample_slicing() -> None:
    d = _two_channel(40, tstart=2.0, score_from=10)
    s = d[5:25]
    assert s.N == 20 and s.tstart == pytest.approx(2.0 + 5 * 0.5)
    np.testing.assert_array_equal(s.y, d.y[5:25])
    np.testing.assert_array_equal(s.u, d.u[5:25])
    assert s.score_from == 5 and d[20:].score_from == 0
    st = d[1:30:3]
    assert st.Ts == 1.5 and st.N == 10 and st.score_from == 3  # samples 1,4,7 are < 10
    np.testing.assert_array_equal(st.y, d.y[1:30:3])
    neg = d[-10:]
    assert neg.N == 10 and neg.tstart == pytest.approx(2.0 + 30 * 0.5)
    one = d[3]
    assert one.N == 1 and one.y[0, 1] == d.y[3, 1]
    assert d[-1].y[0, 0] == d.y[-1, 0]
    idx = d[np.array([2, 4, 6])]
    assert idx == d[2:7:2]
    assert d[np.array([-3, -2, -1])] == d[-3:]
    assert d[[-6, -4]] == d[-6:-3:2]
    assert s.output_names == d.output_names and s.output_units == d.output_units
    # Samples, outputs, inputs (as iddata).
    c = d[:, "q", []]
    assert c.output_names == ["q"] and c.nu == 0 and c.output_units == ["V"]
    np.testing.assert_array_equal(c.y[:, 0], d.y[:, 1])


def test_bad_slices() -> None:
    d = _two_channel(10)
    with pytest.raises(IndexError, match="selects no samples"):
        d[20:30]
    with pytest.raises(ValueError, match="step must be positive"):
        d[::-1]
    with pytest.raises(IndexError, match="at most three"):
        d[1, 2, 3, 4]
    with pytest.raises(IndexError, match="uniformly spaced"):
        d[np.array([1, 2, 5])]
    with pytest.raises(IndexError, match="samples must be a slice"):
        d[np.ones(10, dtype=bool)]
    with pytest.raises(IndexError, match="all non-negative or all negative"):
        d[np.array([-1, 0])]


def test_slicing_is_per_experiment() -> None:
    m = merge(_two_channel(30, 0, tstart=0.0), _two_channel(20, 1, tstart=50.0))
    s = m[2:12]
    assert s.n_experiments == 2 and s.N == [10, 10]
    assert s.tstart == [1.0, 51.0]
    np.testing.assert_array_equal(s.ys[1], m.ys[1][2:12])


# --------------------------------------------------------------------------- channels
def test_select_channels() -> None:
    d = _two_channel()
    s = d.select(outputs=["q", "p"], inputs="F")
    assert s.output_names == ["q", "p"] and s.output_units == ["V", "m"]
    np.testing.assert_array_equal(s.y, d.y[:, [1, 0]])
    assert d.select(outputs=1).output_names == ["q"]
    assert d.select(outputs=-1).output_names == ["q"]
    assert d.select(inputs=[]).nu == 0
    assert d.select() == d
    assert d.select(outputs=slice(0, 1)).output_names == ["p"]
    with pytest.raises(ValueError, match="unknown output channel 'r'; available: \\['p', 'q'\\]"):
        d.select(outputs="r")
    with pytest.raises(ValueError, match="unknown input channel 'G'"):
        d.select(inputs=["G"])
    with pytest.raises(IndexError, match="output channel index 5 out of range"):
        d.select(outputs=5)
    with pytest.raises(ValueError, match="at least one output"):
        d.select(outputs=[])


# --------------------------------------------------------------------------- experiments
def test_experiments_and_merge() -> None:
    a = _two_channel(30, 0, name="A", score_from=3)
    b = _two_channel(20, 1, tstart=9.0, score_from=7)
    m = merge(a, b)
    assert m.n_experiments == 2 and m.name == "A" and m.N == [30, 20]
    assert m.experiment_names == ["Exp1", "Exp2"]  # duplicates renamed
    assert m.score_from == 7
    assert m.experiment(0).y.tolist() == a.y.tolist()
    assert m.experiment(-1).tstart == 9.0
    assert m.experiment("Exp2") == m.experiment(1)
    sub = m.experiment([1, 0])
    assert sub.N == [20, 30] and sub.experiment_names == ["Exp2", "Exp1"]
    assert [e.N for e in m.experiments()] == [30, 20]
    with pytest.raises(IndexError, match="out of range for 2"):
        m.experiment(2)
    with pytest.raises(ValueError, match="unknown experiment 'x'"):
        m.experiment("x")
    # Nested merges and explicit names.
    a2 = IOData(a.y, a.u, a.Ts, output_names=["p", "q"], input_names=["F"],
                output_units=["m", "V"], input_units=["N"], experiment_names=["first"])
    mm = merge(a2, m, name="all")
    assert mm.n_experiments == 3 and mm.name == "all"
    assert mm.experiment_names == ["first", "Exp1", "Exp2"]
    # Normalisation, detrending and slicing keep every experiment.
    assert m.detrend().n_experiments == 2


def test_merge_errors() -> None:
    a = _two_channel(10)
    with pytest.raises(ValueError, match="at least one"):
        merge()
    with pytest.raises(TypeError, match="argument 1 must be IOData"):
        merge(a, np.zeros(3))  # type: ignore[arg-type]
    b = IOData(a.y, a.u, 1.0, output_names=["p", "q"], input_names=["F"],
               output_units=["m", "V"], input_units=["N"])
    with pytest.raises(ValueError, match="Ts = 1"):
        merge(a, b)
    c = IOData(a.y, a.u, a.Ts, output_names=["p", "r"], input_names=["F"])
    with pytest.raises(ValueError, match="channels"):
        merge(a, c)
    e = IOData(a.y, a.u, a.Ts, output_names=["p", "q"], input_names=["F"],
               output_units=["mm", "V"], input_units=["N"])
    with pytest.raises(ValueError, match="units"):
        merge(a, e)


# --------------------------------------------------------------------------- transforms
def test_detrend() -> None:
    t = np.arange(50.0)
    d = merge(IOData(3.0 + 0.5 * t, 1.0 - 2 * t), IOData(-1.0 + 0.1 * t[:30], 2 + 0 * t[:30]))
    d0 = d.detrend()
    for y, u in zip(d0.ys, d0.us, strict=True):
        np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-12)
        np.testing.assert_allclose(u.mean(axis=0), 0.0, atol=1e-12)
    d1 = d.detrend(1)
    for arr in d1.ys + d1.us:
        np.testing.assert_allclose(arr, 0.0, atol=1e-10)
    with pytest.raises(ValueError, match="'order' must be 0"):
        d.detrend(2)
    # NaN outputs (kept) are ignored by the fit and stay NaN.
    y = 2.0 * t
    y[3] = np.nan
    dn = IOData(y, missing="keep").detrend(1)
    assert np.isnan(dn.y[3, 0])
    np.testing.assert_allclose(np.delete(dn.y[:, 0], 3), 0.0, atol=1e-10)


@pytest.mark.parametrize("method", ["std", "range"])
def test_normalize_roundtrip(method: str) -> None:
    m = merge(_two_channel(60, 0), _two_channel(40, 1))
    n, nz = m.normalize(method)  # type: ignore[arg-type]
    assert isinstance(nz, Normalizer)
    y = np.concatenate(n.ys)
    u = np.concatenate(n.us)
    if method == "std":
        np.testing.assert_allclose(y.mean(0), 0, atol=1e-12)
        np.testing.assert_allclose(y.std(0), 1, atol=1e-12)
        np.testing.assert_allclose(u.std(0), 1, atol=1e-12)
    else:
        np.testing.assert_allclose(y.min(0), -1, atol=1e-12)
        np.testing.assert_allclose(y.max(0), 1, atol=1e-12)
        np.testing.assert_allclose(u.max(0), 1, atol=1e-12)
    back = nz.inverse(n)
    for a, b in zip(back.ys + back.us, m.ys + m.us, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    assert back.output_names == m.output_names and back.n_experiments == 2
    # The array helpers are the same maps.
    np.testing.assert_allclose(nz.inverse_outputs(nz.apply_outputs(m.ys[0])), m.ys[0])
    np.testing.assert_allclose(nz.apply_inputs(m.us[1]), n.us[1])
    np.testing.assert_allclose(nz.inverse_inputs(n.us[0]), m.us[0])
    # Statistics come from the data they were fitted to: apply() on other data uses them.
    other = _two_channel(10, 5)
    np.testing.assert_allclose(nz.apply(other).y, (other.y - nz.y_center) / nz.y_scale)


def test_normalize_errors_and_time_series() -> None:
    with pytest.raises(ValueError, match="constant output channel"):
        IOData(np.ones(5)).normalize()
    with pytest.raises(ValueError, match="'method'"):
        IOData(np.arange(5.0)).normalize("minmax")  # type: ignore[arg-type]
    n, nz = IOData(np.arange(5.0)).normalize()
    assert nz.u_center.shape == (0,) and n.nu == 0


def test_replace_with_records_copy() -> None:
    d = _two_channel(20, name="x", score_from=4)
    w = d.with_records(np.zeros((7, 2)), np.ones((7, 1)))
    assert w.N == 7 and w.output_names == d.output_names and w.name == "x" and w.score_from == 4
    ts = d.with_records(np.zeros((7, 2)), input_names=[], input_units=[])
    assert ts.nu == 0
    r = d._replace([np.zeros((3, 2))], [np.zeros((3, 1))], name="y")
    assert r.name == "y" and r.N == 3
    c = d.copy()
    assert c == d and c.y is not d.y
    assert d != d.with_records(d.y + 1, d.u)
    assert d.__eq__(3) is NotImplemented
    with pytest.raises(TypeError):
        hash(d)


# --------------------------------------------------------------------------- display
def test_repr_single_and_multi() -> None:
    d = _two_channel(40, name="bench", score_from=5)
    r = str(d)
    assert r.splitlines()[0] == "Time domain data set with 40 samples."
    assert "Sample time: 0.5 seconds" in r
    assert "Name: bench" in r and "Scoring skips the first 5 samples" in r
    lines = r.splitlines()
    out_i = next(i for i, s in enumerate(lines) if s.startswith("Outputs"))
    assert "Unit (if specified)" in lines[out_i]
    assert lines[out_i + 1].split() == ["p", "m"] and lines[out_i + 2].split() == ["q", "V"]
    assert any(s.split() == ["F", "N"] for s in lines)
    m = merge(d, _two_channel(10))
    rm = str(m)
    assert rm.splitlines()[0] == "Time domain data set containing 2 experiments."
    assert "Exp1" in rm and "40 samples" in rm and "10 samples" in rm
    ts = str(IOData(np.zeros(3)))
    assert "Inputs" not in ts and "Name" not in ts


def test_plot() -> None:
    a = _two_channel(30, 0, name="measured")
    b = a.select(outputs="q", inputs=[]).with_records(a.y[:, 1] + 1)
    b.name = ""
    fig = a.plot(b)
    try:
        assert fig.__class__.__name__ == "Figure"
        axes = fig.axes
        assert [ax.get_ylabel() for ax in axes] == ["p (m)", "q (V)", "F (N)"]
        assert axes[-1].get_xlabel() == "Time (seconds)"
        texts = [t.get_text() for t in axes[0].get_legend().get_texts()]
        assert texts == ["measured", "data 2"]  # "data 2" only appears on the q axis
        assert len(axes[0].lines) == 1 and len(axes[1].lines) == 2
        np.testing.assert_allclose(axes[1].lines[1].get_xdata(), a.time)
        np.testing.assert_allclose(axes[1].lines[1].get_ydata(), a.y[:, 1] + 1)
    finally:
        plt.close(fig)
    m = merge(a, _two_channel(10, 1, tstart=100.0))
    fig = nlid.plot_data(m)
    try:
        texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert texts == ["measured: Exp1", "measured: Exp2"]
        assert fig.axes[0].lines[1].get_xdata()[0] == 100.0
        fig2 = m.plot(fig=fig, experiments=[1])
        assert fig2 is fig and len(fig.axes[0].lines) == 1
    finally:
        plt.close(fig)
    with pytest.raises(TypeError, match="argument 1 must be IOData"):
        a.plot(np.zeros(3))  # type: ignore[arg-type]


# ------------------------------------------------------------------ silent repairs (issue 18)
def test_complex_data_are_refused():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning: a clear error instead
        with pytest.raises(TypeError, match="'y' must be real; got complex"):
            nlid.IOData(np.ones(10) + 1j, np.ones(10), 1.0)
        with pytest.raises(TypeError, match="'u' must be real"):
            nlid.IOData(np.ones(10), [1 + 0j] * 10, 1.0)


def test_normalize_drops_physical_units():
    d = nlid.IOData(np.arange(10.0), np.sin(np.arange(10.0)), 0.1, output_units="rad/s",
                    input_units="V")
    dn, nz = d.normalize()
    assert dn.output_units == ["normalised"] and dn.input_units == ["normalised"]
    back = nz.inverse(dn)
    assert back.output_units == ["rad/s"] and back.input_units == ["V"]
    np.testing.assert_allclose(back.y, d.y)


def test_asarray_of_iodata_is_a_clear_type_error():
    d = nlid.IOData(np.arange(10.0), np.arange(10.0), 1.0)
    with pytest.raises(TypeError, match="not one array: use data.y"):
        np.asarray(d)


def test_row_vectors_hint_at_transposed_arrays():
    with pytest.raises(ValueError, match="looks transposed.*y.T"):
        nlid.IOData(np.ones((1, 50)), np.ones((1, 50)), 1.0)
    with pytest.raises(ValueError, match="looks transposed.*u.T"):
        nlid.IOData(np.ones(50), np.ones((1, 50)), 1.0)


@pytest.mark.parametrize("horizon", ["10", b"1", [3], True])
def test_horizon_must_be_a_number(horizon):
    from nlid.core._model_base import is_simulation_horizon

    with pytest.raises(TypeError, match="'horizon' must be a positive integer or inf"):
        is_simulation_horizon(horizon)
    assert is_simulation_horizon(np.inf) and not is_simulation_horizon(np.int64(3))
    with pytest.raises(ValueError, match="'horizon'"):
        is_simulation_horizon(float("nan"))

"""run_filter's store options: histories with and without covariances, chunked summaries."""

import numpy as np
import pytest
from scipy.signal import lfilter

import nlid


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(5)
    u = rng.normal(size=1000)
    y = lfilter([0, 0.5], [1, -0.8], u) + 0.05 * rng.normal(size=1000)
    y[[7, 300, 301]] = np.nan  # missing samples, some inside a chunk border
    d = nlid.IOData(y, u, 0.1, missing="keep")
    return nlid.arx(nlid.IOData(y[400:], u[400:], 0.1), (1, 1, 1)).state_space(), d, y, u


@pytest.mark.parametrize("kind", ["ekf"] + [pytest.param(k, marks=pytest.mark.slow)
                                             for k in ("ukf", "pf")])
def test_summary_equals_the_whole_record_run(case, kind):
    ss, d, _, _ = case
    filt = nlid.estimator(ss, kind, **({"n_particles": 50} if kind == "pf" else {}))
    full = nlid.run_filter(filt, d, correct_every=3)
    # chunk_size 100 is rounded up to 102 (a multiple of the correction period 3)
    s = nlid.run_filter(filt, d, correct_every=3, store="none", chunk_size=100)
    assert isinstance(s, nlid.FilterSummary) and s.n_samples == 1000
    tol = 1e-7 if kind == "ukf" else 1e-9
    assert s.log_likelihood == pytest.approx(full.log_likelihood, abs=1e-6)
    np.testing.assert_allclose(s.fit_percent, full.fit_percent, atol=tol)
    ok = np.isfinite(d.y[:, 0])
    np.testing.assert_allclose(s.mse, np.mean((d.y[ok] - full.outputs[ok]) ** 2, axis=0),
                               rtol=1e-7)
    np.testing.assert_allclose(s.final_state, full.states[-1], atol=tol)
    np.testing.assert_allclose(s.final_covariance, full.covariances[-1], atol=tol)
    assert s.n_corrected.tolist() == [int(full.corrected.sum())]


@pytest.mark.slow
def test_stream_of_chunks_of_any_size(case):
    ss, d, y, u = case
    filt = nlid.estimator(ss, "ekf")
    full = nlid.run_filter(filt, d, correct_every=2)
    cuts = [0, 7, 333, 334, 900, 1000]
    chunks = ((y[a:b], u[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True))
    s = nlid.run_filter(filt, chunks, correct_every=2, store="none", chunk_size=64)
    assert s.n_samples == 1000
    np.testing.assert_allclose(s.final_state, full.states[-1], atol=1e-12)
    assert s.log_likelihood == pytest.approx(full.log_likelihood, abs=1e-8)


def test_states_store_and_experiments_summaries(case):
    ss, d, y, u = case
    filt = nlid.estimator(ss, "ekf")
    st = nlid.run_filter(filt, d, store="states")
    assert st.covariances is None and st.predicted_covariances is None
    full = nlid.run_filter(filt, d)
    np.testing.assert_allclose(st.states, full.states, atol=1e-12)
    d2 = nlid.IOData([y[:500], y[:300]], [u[:500], u[:300]], 0.1, missing="keep")
    s2 = nlid.run_filter(filt, d2, store="none", chunk_size=128)
    assert [s.n_samples for s in s2] == [500, 300]
    np.testing.assert_allclose(s2[1].final_state, full.states[299], atol=1e-12)


def test_store_errors(case):
    ss, d, y, u = case
    filt = nlid.estimator(ss, "ekf")
    with pytest.raises(ValueError, match="'store' must be one of"):
        nlid.run_filter(filt, d, store="some")
    with pytest.raises(ValueError, match="give only one of them"):
        nlid.run_filter(filt, d, store="all", store_covariances=False)
    with pytest.raises(ValueError, match="'chunk_size' must be a positive integer"):
        nlid.run_filter(filt, d, store="none", chunk_size=0)
    with pytest.raises(ValueError, match="holds no samples"):
        nlid.run_filter(filt, iter([]), store="none")
    with pytest.raises(ValueError, match="chunk 1 has y"):
        nlid.run_filter(filt, iter([(y[:10], u[:10]), (np.zeros((5, 2)), u[:5])]), store="none")
    with pytest.raises(TypeError, match="chunk 0 must be a \\(y, u\\) tuple"):
        nlid.run_filter(filt, iter([y[:10]]), store="none")

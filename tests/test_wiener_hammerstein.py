"""Wiener-Hammerstein (L-N-L) models: recovery of a known system, Jacobians, saving, bad input."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import lfilter

import nlid
from nlid.hw._wiener_hammerstein import _allocations, wh_chain

# The known system: G1 = (0.3 q^-1 + 0.2 q^-2) / (1 - 1.2 q^-1 + 0.5 q^-2), a cubic, and
# G2 = (0.5 + 0.2 q^-1) / (1 - 0.6 q^-1 + 0.3 q^-2).
B1, F1 = [0.0, 0.3, 0.2], [1.0, -1.2, 0.5]
B2, F2 = [0.5, 0.2], [1.0, -0.6, 0.3]


def _cubic(v):
    return v + 0.1 * v**2 - 0.2 * v**3


def _record(N: int = 600, seed: int = 0, noise: float = 0.0) -> tuple[nlid.IOData, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=N)
    y0 = lfilter(B2, F2, _cubic(lfilter(B1, F1, u)))
    y = y0 + noise * rng.normal(size=N)
    return nlid.IOData(y, u, 0.5, input_names=["u"], output_names=["y"]), y0


@functools.lru_cache(maxsize=1)
def _fitted() -> tuple[nlid.WienerHammerstein, nlid.IOData]:
    d, _ = _record()
    return nlid.nlwh(d, (2, 2, 1), nlid.Polynomial1D(3), (2, 2, 0), max_iter=30,
                     progress=False, name="wh"), d


def test_noise_free_system_is_recovered_to_rounding() -> None:
    m, d = _fitted()
    e = np.asarray(m.simulate(d).y).ravel() - d.y.ravel()
    assert np.sqrt(np.mean(e**2)) < 1e-8 * np.std(d.y)
    # The blocks' poles and zeros (invariant under the gain ambiguity).
    np.testing.assert_allclose(np.sort_complex(np.roots(m.first.F)),
                               np.sort_complex(np.roots(F1)), atol=1e-7)
    np.testing.assert_allclose(np.sort_complex(np.roots(m.second.F)),
                               np.sort_complex(np.roots(F2)), atol=1e-7)
    np.testing.assert_allclose(np.roots(m.first.B[1:]), np.roots(B1[1:]), atol=1e-7)
    np.testing.assert_allclose(np.roots(m.second.B), np.roots(B2), atol=1e-7)
    # Up to the gauge: with c1, c2 the blocks' DC gains over the true ones, f^(c1 v) c2 = f(v).
    c1 = (np.sum(m.first.B) / np.sum(m.first.F)) / (np.sum(B1) / np.sum(F1))
    c2 = (np.sum(m.second.B) / np.sum(m.second.F)) / (np.sum(B2) / np.sum(F2))
    v = np.linspace(-1.5, 1.5, 7)
    np.testing.assert_allclose(c2 * m.nonlinearity(c1 * v), _cubic(v), atol=1e-7)
    assert "Split: G1 took the BLA poles" in m.report.termination
    assert m.gauge_fixed is not None and m.gauge_fixed.sum() == 2


@pytest.mark.slow
def test_noisy_record_reaches_the_noise_floor() -> None:
    d, y0 = _record(N=600, seed=1, noise=0.02)
    m = nlid.nlwh(d, (2, 2, 1), nlid.PiecewiseLinear(12), (2, 2, 0), max_iter=20,
                  split_starts=2, progress=False)
    err = np.asarray(m.simulate(d).y).ravel() - y0
    # Against the noise-free output: below the noise's standard deviation (0.02).
    assert np.sqrt(np.mean(err**2)) < 0.02
    lin = nlid.oe(d, (3, 4, 1), initial_state="zero")
    e_lin = np.asarray(lin.simulate(d).y).ravel() - y0
    assert np.sqrt(np.mean(err**2)) < 0.05 * np.sqrt(np.mean(e_lin**2))


def test_jacobian_equals_finite_differences() -> None:
    d, _ = _record(N=120)
    nl = nlid.PiecewiseLinear(5).initialized(np.linspace(-2, 2, 20))
    nb1, nf1, nk1 = np.array([2]), np.array([2]), np.array([1])
    chain = wh_chain(nb1, nf1, nk1, nl.pure_fn(), nl.n_params, 2, 2, 0, 4)
    rng = np.random.default_rng(0)
    theta = np.concatenate([[0.3, 0.2, -1.2, 0.5], nl.theta + 0.01 * rng.normal(size=10),
                            [0.5, 0.2, -0.6, 0.3], 0.1 * rng.normal(size=4)])
    u = jnp.asarray(d.u)

    r = jax.jit(lambda th: chain(th, u, 0))

    J = np.asarray(jax.jacfwd(r)(jnp.asarray(theta)))
    h = 1e-6
    for j in range(theta.size):
        dp, dm = theta.copy(), theta.copy()
        dp[j] += h
        dm[j] -= h
        fd = (np.asarray(r(jnp.asarray(dp))) - np.asarray(r(jnp.asarray(dm)))) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-7, err_msg=f"parameter {j}")


def test_state_space_reproduces_the_simulation() -> None:
    m, d = _fitted()
    ss = m.state_space(x0=np.zeros(m.nx))
    x = np.zeros(m.nx)
    ys = []
    for u in d.u[:50]:
        ys.append(float(np.asarray(ss.h(x, u))[0]))
        x = np.asarray(ss.f(x, u))
    np.testing.assert_allclose(ys, np.asarray(m.simulate(d).y).ravel()[:50], atol=1e-12)
    assert m.nx == m.first.nx + m.second.nx == 4
    assert m.state_prior is not None and m.state_prior[0].shape == (4,)


def test_save_load_round_trip_and_export(tmp_path) -> None:
    m, d = _fitted()
    back = nlid.load(m.save(tmp_path / "wh.nlid"))
    assert type(back) is nlid.WienerHammerstein
    np.testing.assert_array_equal(np.asarray(back.simulate(d).y), np.asarray(m.simulate(d).y))
    np.testing.assert_array_equal(back.gauge_fixed, m.gauge_fixed)
    assert back.report.termination == m.report.termination
    mod = m.export_python(tmp_path / "wh_export.py", Q=1e-3)  # checked against JAX on write
    assert mod.exists()


@pytest.mark.slow
def test_estimated_initial_state() -> None:
    d, _ = _record(N=700, seed=2)
    late = nlid.IOData(d.y[100:], d.u[100:], d.Ts, input_names=["u"], output_names=["y"])
    m = nlid.nlwh(late, (2, 2, 1), nlid.Polynomial1D(3), (2, 2, 0), initial_state="estimate",
                  max_iter=40, progress=False)
    assert m.initial_states.shape == (1, 4) and np.any(m.initial_states != 0)
    e = np.asarray(m.simulate(late, x0=m.initial_states[0]).y).ravel() - late.y.ravel()
    assert np.sqrt(np.mean(e**2)) < 1e-6


@pytest.mark.slow
def test_two_inputs_meet_before_the_nonlinearity() -> None:
    rng = np.random.default_rng(3)
    u = rng.normal(size=(500, 2))
    v = lfilter(B1, F1, u[:, 0]) + lfilter([0.0, 0.4], [1.0, -0.3], u[:, 1])
    y = lfilter(B2, F2, _cubic(0.7 * v))
    d = nlid.IOData(y, u, 1.0)
    m = nlid.nlwh(d, ((2, 1), (2, 1), 1), nlid.Polynomial1D(3), (2, 2, 0), max_iter=40,
                  split_starts=1, progress=False)
    assert m.nu == 2 and m.first.nu == 2
    assert m.report.fit_percent[0] > 99.0
    np.testing.assert_allclose(np.sort_complex(np.roots(m.second.F)),
                               np.sort_complex(np.roots(F2)), atol=1e-3)


def test_allocations_keep_pairs_and_split_them_only_when_forced() -> None:
    pair = np.roots([1.0, -1.2, 0.5])
    roots = np.concatenate([pair, [0.3]])
    got = _allocations(roots, 2)
    assert len(got) == 1 and np.allclose(np.sort_complex(got[0][0]), np.sort_complex(pair))
    forced = _allocations(pair, 1)  # one pole of a pair: two real roots at its modulus
    assert len(forced) == 1
    np.testing.assert_allclose(np.abs(forced[0][0]), np.abs(pair[0]))
    assert len(_allocations(np.array([0.1, 0.2, 0.3, 0.4]), 2)) == 6


def test_bad_input_is_named() -> None:
    d, _ = _record(N=100)
    with pytest.raises(ValueError, match="'nb1' must be >= 1"):
        nlid.nlwh(d, (0, 2, 1), nlid.PiecewiseLinear(3), (2, 2, 0), progress=False)
    with pytest.raises(ValueError, match=r"'orders' must be a sequence \(nb2, nf2, nk2\)"):
        nlid.nlwh(d, (2, 2, 1), nlid.PiecewiseLinear(3), (2, 2), progress=False)
    with pytest.raises(TypeError, match="'nonlinearity' must be a static nonlinearity"):
        nlid.nlwh(d, (2, 2, 1), "tanh", (2, 2, 0), progress=False)
    with pytest.raises(ValueError, match="'initial_state'"):
        nlid.nlwh(d, (2, 2, 1), None, (2, 2, 0), initial_state="auto", progress=False)
    with pytest.raises(ValueError, match="max_splits"):
        nlid.nlwh(d, (4, 4, 1), None, (4, 4, 0), max_splits=3, progress=False)
    y = d.y.copy()
    y[5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        nlid.nlwh(nlid.IOData(y, d.u, d.Ts, missing="keep"), (2, 2, 1), None, (2, 2, 0),
                  progress=False)
    with pytest.raises(ValueError, match="has no parameters"):
        m, _ = _fitted()
        nlid.WienerHammerstein(m.first, nlid.PiecewiseLinear(3), m.second)


def test_split_starts_are_reported_and_one_start_takes_the_proxy_best() -> None:
    m, d = _fitted()
    assert "short joint search from the splits ranked 1:" in m.report.termination
    one = nlid.nlwh(d, (2, 2, 1), nlid.Polynomial1D(3), (2, 2, 0), max_iter=5, split_starts=1,
                    progress=False)
    assert "short joint search" not in one.report.termination
    assert one.report.iterations <= 5
    # the proxy's best split is the first of the ranking: G1 starts with its poles
    assert "4 splits scored" in one.report.termination

"""Accuracy of simulation-focus nonlinear ARX estimation with cubic regressors."""

from __future__ import annotations

import numpy as np
import pytest

import nlid


def _fit(y: np.ndarray, yhat: np.ndarray) -> float:
    return 100.0 * (1.0 - np.linalg.norm(y - yhat) / np.linalg.norm(y - y.mean()))


def _self_limiting_system(n: int = 1500, seed: int = 0) -> tuple[np.ndarray, nlid.IOData]:
    """``x(t) = 1.5 x(t-1) − 0.56 x(t-3) + 0.05 u(t-1) − 0.02 x(t-1)³``, ``y = x + noise``.

    The linear part alone is unstable (poles of modulus 1.03); the cubic term keeps the
    oscillation bounded. The one-step least-squares fit of the cubic regressors (noise on the
    measured outputs) is unstable in free run, which is the start that used to trap the search.
    """
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.standard_normal(n // 10), 10)
    x = np.zeros(n)
    for t in range(3, n):
        x[t] = 1.5 * x[t - 1] - 0.56 * x[t - 3] + 0.05 * u[t - 1] - 0.02 * x[t - 1] ** 3
    y = x + 0.05 * x.std() * rng.standard_normal(n)
    return x, nlid.IOData(y[:, None], u[:, None], Ts=1.0, output_names=["y"], input_names=["u"])


def test_simulation_focus_recovers_self_limiting_system():
    x, data = _self_limiting_system()
    names = ["y", "u"]
    regs = [nlid.LinearRegressor(names, [1, 3]), nlid.PolynomialRegressor(names, [1, 3], order=3)]
    m = nlid.nlarx(data, regs, nlid.WaveletNetwork(2), focus="simulation", search="gna",
                   progress=False)
    # Before the plain-lag linear start this stopped near 14 % (against the noise-free output).
    assert m.estimation_start == "linear model (simulation focus)"
    assert _fit(x, m.simulate(data).y[:, 0]) > 60.0


@pytest.mark.slow
def test_robot_arm_default_call_accuracy(robot_arm_real: nlid.IOData):
    """The documented robot-arm call with default options (two estimations, ~15 s of CPU)."""
    est = robot_arm_real
    assert est.N == 1984
    names = ["Angular Velocity", "Torque"]
    L = nlid.LinearRegressor(names, range(1, 8, 2))
    P = nlid.PolynomialRegressor(names, range(1, 8, 2), order=3)
    # (the fit on the whole record is checked in test_real_robot_arm.py)
    # trained on the first two thirds, the free run of the last third stays bounded
    n = est.N * 2 // 3
    m2 = nlid.nlarx(est[:n], [L, P], nlid.WaveletNetwork(3), focus="simulation", search="gna",
                    progress=False)
    assert float(nlid.compare(est[:n], m2).fits["model1"][0, 0]) >= 80.2
    assert np.all(np.isfinite(m2.simulate(est[n:]).y))


def test_stable_own_lags_moves_the_roots_and_keeps_the_lags():
    """Closed form: the damped y-lag coefficients a_k ρ^k have their largest root at 0.98, the
    missing lags stay zero, the input terms are unchanged, and a stable fit is returned as is."""
    from nlid.narx._estimate import _stable_own_lags

    _, data = _self_limiting_system(300)
    m = nlid.nlarx(data, [nlid.LinearRegressor(["y", "u"], [1, 3])], nlid.LinearFcn(),
                   max_iter=0, progress=False)
    assert m.regressor_names == ["y(t-1)", "y(t-3)", "u(t-1)", "u(t-3)"]
    nz = m.normalization
    # a physical y-recursion y(t) = 1.5 y(t-1) - 0.56 y(t-3) (roots of modulus 1.03)
    L = np.array([1.5, -0.56, 0.3, -0.1]) * np.r_[nz["regressor_scale"][:2], 1, 1]
    L[:2] /= nz["output_scale"][0]
    assert np.max(np.abs(np.roots([1.0, -1.5, 0.0, 0.56]))) > 1.0
    damped = _stable_own_lags(m, L, 0)
    rho = damped[0] / L[0]
    np.testing.assert_allclose(damped[1], L[1] * rho ** 3, rtol=1e-12)
    np.testing.assert_array_equal(damped[2:], L[2:])
    a = [1.0, -1.5 * rho, 0.0, 0.56 * rho ** 3]
    np.testing.assert_allclose(np.max(np.abs(np.roots(a))), 0.98, rtol=1e-10)
    stable = L.copy()
    stable[:2] *= 0.5
    np.testing.assert_array_equal(_stable_own_lags(m, stable, 0), stable)


def test_linear_output_error_on_the_real_robot_arm(robot_arm_real: nlid.IOData):
    """A linear model in simulation focus (OE(8,8,1) as a nonlinear ARX) on the real record: the
    one-step start is unstable in free run there; from it the search stayed on a diverging
    simulation (and the state prior failed on its overflowing states)."""
    names = ["Angular Velocity", "Torque"]
    m = nlid.nlarx(robot_arm_real, [nlid.LinearRegressor(names, range(1, 9))], nlid.LinearFcn(),
                   focus="simulation", progress=False)
    assert m.estimation_start == "one-step least squares, damped to a stable free run"
    assert float(nlid.compare(robot_arm_real, m).fits["model1"][0, 0]) >= 90.0
    assert m.state_prior is not None


def test_damped_start_only_when_it_simulates_better():
    """An integrator's one-step root just outside the unit circle is the better start over the
    record and is kept; a start whose free run overflows is replaced by its damped copy."""
    from nlid.narx._estimate import _residual_functions, _stabler_start

    rng = np.random.default_rng(2)
    u = np.repeat(rng.standard_normal(30), 10)
    y = np.cumsum(0.1 * u) + 0.01 * rng.standard_normal(300)  # a position: pole at 1
    data = nlid.IOData(y, u, Ts=1.0, output_names="y", input_names="u")
    m = nlid.nlarx(data, [nlid.LinearRegressor(["y", "u"], [1])], nlid.LinearFcn(),
                   max_iter=0, progress=False)
    ys, us = m._records(data)
    resid, _ = _residual_functions(m, ys, us, "simulation")
    nz = m.normalization

    def theta_with_pole(pole: float) -> np.ndarray:
        th = m.get_theta().copy()
        th[0] = pole * nz["regressor_scale"][0] / nz["output_scale"][0]  # L of y(t-1)
        return th

    near = theta_with_pole(1.001)
    np.testing.assert_array_equal(_stabler_start(m, resid, near), near)
    far = theta_with_pole(20.0)  # 20**300 overflows
    chosen = _stabler_start(m, resid, far)
    assert not np.array_equal(chosen, far)
    np.testing.assert_allclose(chosen[0] * nz["output_scale"][0] / nz["regressor_scale"][0], 0.98,
                               rtol=1e-12)
    np.testing.assert_array_equal(m.get_theta(), nlid.nlarx(
        data, [nlid.LinearRegressor(["y", "u"], [1])], nlid.LinearFcn(), max_iter=0,
        progress=False).get_theta())  # the model's own parameters are left as they were

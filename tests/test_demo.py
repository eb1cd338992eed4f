"""The demo's filter settings (``nlid._demo``); the whole demo runs in tests/test_cli.py."""

import numpy as np

import nlid
from nlid._demo import UKF_OPTIONS, _greybox_form


def test_greybox_ukf_spreads_its_sigma_points_over_the_state_prior():
    # The demo's grey-box form starts the filters at rest from the model's state prior (speeds
    # spread by ±18.5 rad/s), where the friction bends sharply near zero speed. With the
    # default α = 1e-3 the unscented transform extrapolates that local curvature over the prior
    # (measured: 61 rad/s rms over the first 50 samples); with the demo's option the UKF
    # follows the record as the EKF does (1.5 rad/s rms; EKF 1.6; the sensor noise's std is
    # 2.1 rad/s).
    val = nlid.datasets.robot_arm()[1].resample(1, 10)[:50]
    truth = nlid.datasets.robot_arm_truth()["parameters"]
    # A predictor form near the demo's estimate (K, Λ and the state prior, rounded), unfitted.
    pm = nlid.models.robot_arm(val, predictor=True, values=truth,
                               K=np.array([1.0, -1.3, 103.0, -7.5, -22.0]))
    pm.noise_variance = np.array([[2.35]])
    speeds = 18.5**2 * np.array([[1.0, 0.97, 0.96], [0.97, 1.0, 0.99], [0.96, 0.99, 1.0]])
    prior = np.zeros((5, 5))
    prior[:2, :2] = [[9e-3, 6e-3], [6e-3, 5e-3]]
    prior[2:, 2:] = speeds
    pm.state_prior = (np.zeros(5), prior)
    ss = _greybox_form(pm, val)
    assert np.all(np.sqrt(np.diag(ss.P0)[2:5]) > 15.0)  # the wide prior the option is for

    def rms(**options):
        r = nlid.run_filter(nlid.estimator(ss, "ukf", **options), val, correct_every=10)
        return float(np.sqrt(np.mean((r.outputs - val.y) ** 2)))

    assert rms(**UKF_OPTIONS["greybox"]) < 2.5
    assert rms() > 10.0  # the default's failure, so that the check above is not vacuous


def test_held_out_noise_factors_reproduce_the_tuned_noise():
    # The demo learns one factor on Q and one on R for a model fitted on half the estimation
    # data and scales the full model's own noise by them. Applied to the very form they were
    # learned on, the factors must give back tune_noise's own Q, R and S (S: correlated noise).
    import jax.numpy as jnp

    from nlid._demo import _held_out, _ModelRun, _scaled_noise, _tuned_forms

    rng = np.random.default_rng(3)
    N = 400
    u = rng.standard_normal(N)
    x = np.zeros(2)
    y = np.empty(N)
    for k in range(N):
        e = 0.3 * rng.standard_normal()
        y[k] = x[0] + e
        x = np.array([[0.8, 0.2], [-0.1, 0.7]]) @ x + np.array([0.5, 0.2]) * u[k] \
            + np.array([0.4, 0.1]) * e
    d = nlid.IOData(y, u, 1.0)
    K = np.array([[0.2], [0.05]])  # a recipe of the K Λ Kᵀ kind, deliberately off in level
    ss = nlid.StateSpaceForm(
        f=lambda x, u: jnp.array([[0.8, 0.2], [-0.1, 0.7]]) @ x + jnp.array([0.5, 0.2]) * u[0],
        h=lambda x, u: x[:1], nx=2, nu=1, Q=K @ K.T + 1e-4 * np.eye(2), R=np.eye(1) * 0.5,
        S=K * 0.5, P0=np.eye(2))
    want, info = nlid.tune_noise(ss, d, "ekf", "scalar", objective="prediction",
                                 correct_every=10, return_info=True)
    got = _scaled_noise(ss, info.theta)
    for name in ("Q", "R", "S"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-9,
                                   atol=1e-12)
    assert not np.allclose(want.Q, ss.Q)  # the tuning moved the level
    # what is tuned on: a model of the first half, run over the second half
    assert _held_out(lambda a, b: (a.N, b.N), d, quick=False) == ((200, 200), d[200:])
    assert _held_out(lambda a, b: None, d, quick=True) is None
    run = _ModelRun("lin", "linear", None, "", 0.0, 0.0, 0.0, 0.0, d, ss, tune_on=(ss, d))
    assert _tuned_forms(run, quick=True) == {}

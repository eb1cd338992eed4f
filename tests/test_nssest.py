"""nlssest: segments, loss, gradients, recovery of known systems, the MathWorks recipe, errors."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import nlid
from nlid.nss._estimate import _make_losses, segment_data


def _truth(Ts: float) -> nlid.NeuralStateSpace:
    """A known small neural SS: N = W1 tanh(W0 [x; u]), W1 chosen so W1 W0 = M (stable)."""
    m = nlid.NeuralStateSpace(2, 1, 3, Ts, state_network=nlid.MLP([4], "tanh"),
                              output_network=nlid.MLP([3], "tanh"), key=11)
    if Ts == 0:  # dx/dt ≈ A x + B u near 0, A Hurwitz
        M = np.array([[-1.0, 2.0, 0.0], [-2.0, -1.5, 2.0]])
    else:  # x+ ≈ (I + A) x + B u, eigenvalues inside the unit circle
        M = np.array([[-0.4, 0.3, 0.0], [-0.3, -0.5, 0.8]])
    W0 = np.asarray(m.state_network.weights[0])
    W1 = M @ np.linalg.pinv(W0)
    net = eqx.tree_at(lambda n: n.weights, m.state_network, (jnp.asarray(W0), jnp.asarray(W1)))
    return m.with_core(eqx.tree_at(lambda c: c.state_net, m.core, net))


def _experiment(truth, n, seed, dt):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1.5, 1.5, size=n // 5 + 1), 5)[:n, None]  # random steps
    out = truth.simulate(u, np.zeros(2), Ts=dt if truth.continuous else None)
    return nlid.IOData(out.y, u, dt)


@pytest.mark.slow
@pytest.mark.parametrize(("Ts", "dt", "epochs", "n"), [(1.0, 1.0, 2500, 300),
                                                        (0.0, 0.2, 1200, 200)])
def test_recovery_of_known_system(Ts, dt, epochs, n):
    """> 98 % simulation fit on fresh data, discrete (about 10 s) and continuous (about 30 s)."""
    truth = _truth(Ts)
    est = nlid.merge(_experiment(truth, n, 1, dt), _experiment(truth, n, 2, dt))
    val = _experiment(truth, 400, 3, dt)  # fresh input, never trained on
    kw = {"steps_per_sample": 1} if Ts == 0 else {}
    m0 = nlid.NeuralStateSpace(2, 1, 3, Ts, state_network=nlid.MLP([8], "tanh"),
                               output_network=nlid.MLP([8], "tanh"), key=0, **kw)
    m = nlid.nlssest(est, m0, epochs=epochs,
                     learning_rate=optax.cosine_decay_schedule(0.02, epochs), window=20,
                     progress=False)
    fit = nlid.fit_percent(val.y, m.simulate(val).y)
    assert np.all(fit > 98.0), fit
    assert m.report.method == "NLSSEST" and m.report.search == "adam"
    assert m.report.iterations == epochs and len(m.training_history["train_loss"]) == epochs


def test_segments_windows_overlap_and_tail():
    ys = [np.zeros((100, 2)), np.zeros((45, 2))]
    us = [np.zeros((100, 1)), np.zeros((45, 1))]
    segs, L = segment_data(ys, us, 30, 10)
    assert L == 30
    assert segs == [(0, 0, 30), (0, 20, 50), (0, 40, 70), (0, 60, 90), (0, 70, 100),
                    (1, 0, 30), (1, 15, 45)]
    segs, L = segment_data(ys, us, None, 0)
    assert segs == [(0, 0, 100), (1, 0, 45)] and L == 100
    with pytest.raises(ValueError, match="longer than experiment 1"):
        segment_data(ys, us, 50, 0)


@pytest.fixture(scope="module")
def small():
    truth = _truth(1.0)
    d = nlid.merge(_experiment(truth, 60, 1, 1.0), _experiment(truth, 45, 2, 1.0),
                   _experiment(truth, 50, 3, 1.0))
    m0 = nlid.NeuralStateSpace(2, 1, 3, 1.0, state_network=nlid.MLP([5], "tanh"),
                               output_network=nlid.MLP([2], "sigmoid"), key=1)
    return d, m0


def test_initial_loss_is_mean_abs_simulation_error(small):
    """The recorded loss before the first update equals the MAE of segment simulations."""
    d, m0 = small
    m = nlid.nlssest(d, m0, epochs=1, learning_rate=1e-3, window=15, overlap=5,
                     validate_last_experiment=True, progress=False)
    errs = []
    train = d.experiment([0, 1])
    for y, u in zip(train.ys, train.us, strict=True):
        for _, a, b in segment_data([y], [u], 15, 5)[0]:
            sim = m0.simulate(u[a:b], y[a, :2])
            errs.append(np.abs(sim.y - y[a:b]))
    ref = np.mean(np.concatenate(errs))
    np.testing.assert_allclose(m.training_history["train_loss"][0], ref, rtol=1e-12)
    yv, uv = d.ys[2], d.us[2]
    vref = np.mean(np.abs(m0.simulate(uv, yv[0, :2]).y - yv))
    np.testing.assert_allclose(m.training_history["validation_loss"][0], vref, rtol=1e-12)


def test_loss_gradient_matches_finite_differences(small):
    d, m0 = small
    y, u = d.ys[0][:20], d.us[0][:20]
    params, static = eqx.partition(m0.core, eqx.is_inexact_array)
    for err_fn, wd in ((jnp.square, 0.1),):
        _, loss = _make_losses(static, err_fn, wd, 1.0)
        args = (jnp.asarray(y[None, 0, :2]), jnp.asarray(u[None]), jnp.asarray(y[None]),
                jnp.ones((1, 20, 3)), jnp.ones(1))
        g = jax.jit(jax.grad(loss))(params, *args)
        loss = jax.jit(loss)
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        gflat = jax.flatten_util.ravel_pytree(g)[0]
        rng = np.random.default_rng(0)
        for i in rng.choice(flat.size, 6, replace=False):
            e = jnp.zeros_like(flat).at[i].set(1e-6)
            fd = (loss(unravel(flat + e), *args) - loss(unravel(flat - e), *args)) / 2e-6
            np.testing.assert_allclose(gflat[i], fd, rtol=1e-5, atol=1e-9)


def test_training_reduces_loss_and_sets_results(small):
    d, m0 = small
    m = nlid.nlssest(d, m0, epochs=40, learning_rate=0.02, window=15,
                     validate_last_experiment=True, progress=False, epochs_per_call=15)
    h = m.training_history
    assert h["train_loss"][-1] < 0.5 * h["train_loss"][0]
    assert h["validation_loss"][-1] < h["validation_loss"][0]
    assert m.report.fit_per_experiment.shape == (2, 3)  # the validation experiment is held out
    assert m.noise_variance.shape == (3, 3) and m.process_noise.shape == (2, 2)
    assert m.output_names == d.output_names and m.state_names == d.output_names[:2]
    # m0 untouched
    np.testing.assert_array_equal(m0.parameters()["state_W0"],
                                  nlid.NeuralStateSpace(2, 1, 3, 1.0,
                                                        state_network=nlid.MLP([5], "tanh"),
                                                        output_network=nlid.MLP([2], "sigmoid"),
                                                        key=1).parameters()["state_W0"])
    assert "Estimated using NLSSEST" in str(m)
    # Fused epochs (15 per call, the last call padded) give the same result as 1 per call.
    m1 = nlid.nlssest(d, m0, epochs=40, learning_rate=0.02, window=15,
                      validate_last_experiment=True, progress=False, epochs_per_call=1)
    np.testing.assert_allclose(m1.parameters()["state_W1"], m.parameters()["state_W1"],
                               rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_minibatches_are_seeded(small):
    d, m0 = small
    kw = dict(epochs=5, learning_rate=0.01, window=15, batch_size=3, progress=False)
    a = nlid.nlssest(d, m0, key=0, **kw)
    b = nlid.nlssest(d, m0, key=0, **kw)
    c = nlid.nlssest(d, m0, key=jax.random.PRNGKey(7), **kw)
    np.testing.assert_array_equal(a.parameters()["state_W0"], b.parameters()["state_W0"])
    assert not np.allclose(a.parameters()["state_W0"], c.parameters()["state_W0"])
    n_seg = len(segment_data(d.ys, d.us, 15, 0)[0])
    assert a.report.iterations == 5 * -(-n_seg // 3)
    with pytest.raises(ValueError, match="key"):
        nlid.nlssest(d, m0, **kw)


def test_early_stopping_keeps_best_weights(small):
    d, m0 = small
    # A large step makes the validation loss jump about; patience 3 stops early.
    m = nlid.nlssest(d, m0, epochs=300, learning_rate=0.3, window=15, patience=3,
                     validate_last_experiment=True, progress=False)
    v = np.asarray(m.training_history["validation_loss"])
    assert len(v) < 300 and "did not improve" in m.report.termination
    best = int(np.argmin(v))
    assert len(v) - 1 - best == 3
    yv, uv = d.ys[2], d.us[2]
    np.testing.assert_allclose(np.mean(np.abs(m.simulate(uv, yv[0, :2]).y - yv)), v[best],
                               rtol=1e-10)


@pytest.mark.slow
def test_weight_decay_shrinks_weights(small):
    d, m0 = small
    kw = dict(epochs=30, learning_rate=0.02, window=15, loss="mse")
    a = nlid.nlssest(d, m0, progress=True, **kw)  # the bar (stderr) must not disturb anything
    b = nlid.nlssest(d, m0, weight_decay=0.05, progress=False, **kw)

    def norm(m):
        return sum(np.sum(w**2) for k, w in m.parameters().items() if "_W" in k)

    assert norm(b) < norm(a)


@pytest.mark.slow
def test_seed_recipe_small(tmp_path):
    """The example's pipeline on the embedded robot-arm data (fewer epochs than the 1,500)."""
    est, _ = nlid.datasets.robot_arm()
    e2 = est.resample(1, 10).resample(1, 2)
    e2n, _ = e2.normalize()
    x = nlid.lagged_states(e2n, 7, 7)
    parts, pt = [], 0
    for _ in range(4):
        parts.append(x[pt:pt + 300] if pt + 300 <= x.N else x[pt:])
        pt += 280
    data = nlid.merge(*parts)
    nss = nlid.NeuralStateSpace(14, 1, 15, 0.01, state_network=nlid.MLP([14], "sigmoid"),
                                output_network=nlid.MLP([1], "sigmoid", weights_init="ones"),
                                key=5)
    nss = nlid.nlssest(data, nss, epochs=300, learning_rate=0.02, batch_size=300,
                       validate_last_experiment=True, progress=False)
    v = nss.training_history["validation_loss"]
    assert v[-1] < 0.5 * v[0]
    fit = nlid.fit_percent(x.y, nss.simulate(x).y)
    assert fit[-1] > 60.0, fit
    ss = nss.state_space(data=x)
    assert ss.Q.shape == (14, 14) and ss.R.shape == (15, 15)
    path = nss.export_python(tmp_path / "nss_functions.py")
    assert path.exists()


def test_bad_input(small):
    d, m0 = small
    with pytest.raises(ValueError, match=r"has 2 output\(s\); the model needs 3: its 2 state"):
        nlid.nlssest(d.select(outputs=[0, 1]), m0, epochs=1)
    with pytest.raises(ValueError, match="'window' = 50 samples is longer than experiment 1"):
        nlid.nlssest(d, m0, epochs=1, window=50)
    with pytest.raises(ValueError, match="'learning_rate'"):
        nlid.nlssest(d, m0, epochs=1, learning_rate=0.0)
    with pytest.raises(ValueError, match="'learning_rate'"):
        nlid.nlssest(d, m0, epochs=1, learning_rate=-0.1)
    with pytest.raises(ValueError, match="'loss'"):
        nlid.nlssest(d, m0, epochs=1, loss="huber")
    with pytest.raises(ValueError, match="'overlap'"):
        nlid.nlssest(d, m0, epochs=1, window=10, overlap=10)
    with pytest.raises(ValueError, match="'overlap' needs 'window'"):
        nlid.nlssest(d, m0, epochs=1, overlap=3)
    with pytest.raises(ValueError, match="'epochs'"):
        nlid.nlssest(d, m0, epochs=0)
    with pytest.raises(ValueError, match="validate_last_experiment"):
        nlid.nlssest(d, m0, epochs=1, patience=3)
    with pytest.raises(ValueError, match="at least two experiments"):
        nlid.nlssest(d.experiment(0), m0, epochs=1, validate_last_experiment=True)
    with pytest.raises(TypeError, match="'model'"):
        nlid.nlssest(d, object(), epochs=1)
    with pytest.raises(ValueError, match="Ts"):
        nlid.nlssest(d, nlid.NeuralStateSpace(2, 1, 3, 0.5, state_network=nlid.MLP([2]),
                                              output_network=nlid.MLP([2]), key=0), epochs=1)


@pytest.mark.slow
def test_default_schedule_and_identity_start_on_known_system():
    """A float learning rate decays by default (cosine) and settles where a constant one rattles.

    The known system of ``test_recovery_of_known_system`` (about 20 s): the default run recovers
    it to > 98 % simulation fit on fresh data and ends with a lower training loss than the same
    run with ``schedule="constant"``; the untrained default model holds its state.
    """
    truth = _truth(1.0)
    est = nlid.merge(_experiment(truth, 300, 1, 1.0), _experiment(truth, 300, 2, 1.0))
    val = _experiment(truth, 400, 3, 1.0)
    m0 = nlid.NeuralStateSpace(2, 1, 3, 1.0, state_network=nlid.MLP([8], "tanh"),
                               output_network=nlid.MLP([8], "tanh"), key=0)
    x0 = np.array([0.3, -0.2])
    np.testing.assert_array_equal(m0.simulate(np.ones((5, 1)), x0).y[:, :2], np.tile(x0, (5, 1)))
    kw = dict(epochs=2500, learning_rate=0.02, window=20, progress=False)
    m = nlid.nlssest(est, m0, **kw)
    const = nlid.nlssest(est, m0, schedule="constant", **kw)
    fit = nlid.fit_percent(val.y, m.simulate(val).y)
    assert np.all(fit > 98.0), fit
    assert m.training_history["train_loss"][-1] < const.training_history["train_loss"][-1]


@pytest.mark.slow
def test_real_robot_arm_record_default_run(robot_arm_real):
    """The lagged-state workflow on the measured robot-arm record (about 20 s on 2 cores).

    Defaults only: the simulated first state (``y(t-1)``) fits >= 67.2 % on the whole record,
    above MATLAB's 65.19 % on the same record and workflow.
    """
    e2n, _ = robot_arm_real.resample(1, 2).normalize()
    xy = nlid.lagged_states(e2n, 7, 7)
    nx = xy.ny - 1
    parts = [xy[s:min(s + 300, xy.N)] for s in (0, 280, 560, 840)]
    model = nlid.NeuralStateSpace(
        nx, 1, nx + 1, xy.Ts,
        state_network=nlid.MLP([nx], activation="sigmoid", weights_init="glorot"),
        output_network=nlid.MLP([1], activation="sigmoid", weights_init="ones"), key=5)
    m = nlid.nlssest(nlid.merge(*parts), model, epochs=1500, learning_rate=0.02,
                     batch_size=300, validate_last_experiment=True, key=5, progress=False)
    m.name = "nss"
    fits = nlid.compare(xy, m).fits["nss"][0]
    assert fits[0] >= 67.2, fits
    assert fits[-1] >= 70.0, fits

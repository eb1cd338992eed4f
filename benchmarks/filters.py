"""Benchmark of nlid's state estimators against filterpy and a NumPy particle filter.

Model (the shape of the MathWorks example's neural state-space model): 14 states, 1 input, 1 output,

    x+ = x + W2·sigmoid(W1·[x; u] + b) + w,     y = x₁ + v,

with a 14-unit hidden layer, full-rank Q and scalar R; 20,000 samples; correct every 10th.

Figures (best of several repeats, compile time excluded and reported separately):

* whole-record throughput (steps/s) of ``nlid.run_filter`` with the EKF and UKF against filterpy's
  EKF (with the hand-written nonlinear predict its documentation asks for) and UKF;
* online latency of one predict + correct through the object API (and the fused ``step``), against
  filterpy's per-step calls;
* the same for the NumPy-only filter module ``nlid.export_filter`` writes (from a NumPy twin of
  the model written below), timed interleaved with filterpy in the same run, and its largest
  difference from ``nlid.run_filter`` over the first 2,000 samples;
* particle-steps per second of the particle filter at 1,000 and 10,000 particles against a
  NumPy-vectorised bootstrap filter written below.

Run: ``python benchmarks/filters.py`` (needs the ``benchmark`` extra: ``pip install filterpy``).
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import nlid

NX, NU, NY, HIDDEN = 14, 1, 1, 14
N_SAMPLES = 20_000
EVERY = 10


def make_model(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    W1 = rng.normal(size=(HIDDEN, NX + NU)) / np.sqrt(NX + NU)
    b = 0.1 * rng.normal(size=HIDDEN)
    # W2 = -η W1ₓᵀ makes the update a descent step on a convex potential, so simulated
    # trajectories stay bounded over long records (the filters do not rely on this).
    W2 = -0.3 * W1[:, :NX].T
    G = rng.normal(size=(NX, NX)) / np.sqrt(NX)
    Q = 1e-4 * (G @ G.T + 0.1 * np.eye(NX))
    R = np.array([[1e-2]])
    return dict(W1=W1, b=b, W2=W2, Q=Q, R=R, x0=np.zeros(NX), P0=1e-2 * np.eye(NX))


def jax_functions(m: dict) -> tuple[Callable, Callable]:
    W1, b, W2 = (jnp.asarray(m[k]) for k in ("W1", "b", "W2"))

    def f(x, u):
        return x + W2 @ jax.nn.sigmoid(W1 @ jnp.concatenate([x, u]) + b)

    def h(x, u):
        return x[:1]

    return f, h


def simulate(m: dict, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = np.sin(np.arange(n) * 0.01)[:, None] + 0.5 * rng.normal(size=(n, NU))
    Lq = np.linalg.cholesky(m["Q"])
    x = m["x0"].copy()
    ys = np.empty((n, NY))
    W1, b, W2 = m["W1"], m["b"], m["W2"]
    for k in range(n):
        ys[k] = x[:1] + np.sqrt(m["R"][0, 0]) * rng.normal()
        x = x + W2 @ (1 / (1 + np.exp(-(W1 @ np.concatenate([x, u[k]]) + b)))) \
            + Lq @ rng.normal(size=NX)
    return ys, u


def best_time(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), times


# ---------------------------------------------------------------------------------------------
# filterpy baselines
# ---------------------------------------------------------------------------------------------


def filterpy_ekf_run(m: dict, y: np.ndarray, u: np.ndarray, n: int) -> np.ndarray:
    from filterpy.kalman import ExtendedKalmanFilter

    W1, b, W2, Q = m["W1"], m["b"], m["W2"], m["Q"]
    W1x = W1[:, :NX]
    H = np.zeros((1, NX))
    H[0, 0] = 1.0
    ekf = ExtendedKalmanFilter(NX, NY, NU)
    ekf.x, ekf.P, ekf.Q, ekf.R = m["x0"].copy(), m["P0"].copy(), Q.copy(), m["R"].copy()
    eye = np.eye(NX)
    out = np.empty((n, NX))

    def hj(x):
        return H

    def hx(x):
        return x[:1]

    for k in range(n):
        if k % EVERY == 0:
            ekf.update(y[k], hj, hx)
        out[k] = ekf.x
        # filterpy's EKF predict is linear; its docs ask for a hand-written nonlinear predict.
        x = ekf.x
        s = 1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u[k]]) + b)))
        F = eye + W2 @ ((s * (1 - s))[:, None] * W1x)
        ekf.x = x + W2 @ s
        ekf.P = F @ ekf.P @ F.T + Q
    return out


def filterpy_ukf(m: dict, alpha: float):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    W1, b, W2 = m["W1"], m["b"], m["W2"]

    def fx(x, dt, u):
        return x + W2 @ (1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u]) + b))))

    def hx(x):
        return x[:1]

    pts = MerweScaledSigmaPoints(NX, alpha=alpha, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(NX, NY, 1.0, hx, fx, pts)
    ukf.x, ukf.P, ukf.Q, ukf.R = m["x0"].copy(), m["P0"].copy(), m["Q"].copy(), m["R"].copy()
    # update() uses the sigma points of the last predict; give it those of (x0, P0).
    ukf.sigmas_f = pts.sigma_points(ukf.x, ukf.P)
    return ukf


def filterpy_ukf_run(m: dict, y: np.ndarray, u: np.ndarray, n: int, alpha: float) -> np.ndarray:
    ukf = filterpy_ukf(m, alpha)
    out = np.empty((n, NX))
    for k in range(n):
        if k % EVERY == 0:
            ukf.update(y[k])
        out[k] = ukf.x
        ukf.predict(u=u[k])
    return out


def filterpy_online(m: dict, y: np.ndarray, u: np.ndarray, nl: int, kind: str
                    ) -> Callable[[], None]:
    """A loop of ``nl`` filterpy predict + update calls (the per-step online cost)."""
    if kind == "ukf":
        fuk = filterpy_ukf(m, 1e-3)

        def run_ukf() -> None:
            for k in range(nl):
                fuk.predict(u=u[k])
                fuk.update(y[k])

        return run_ukf
    from filterpy.kalman import ExtendedKalmanFilter

    W1, b, W2, Q = m["W1"], m["b"], m["W2"], m["Q"]
    W1x, eye = W1[:, :NX], np.eye(NX)
    fek = ExtendedKalmanFilter(NX, NY, NU)
    fek.x, fek.P, fek.Q, fek.R = m["x0"].copy(), m["P0"].copy(), Q, m["R"]
    H = np.zeros((1, NX))
    H[0, 0] = 1

    def hj(x: np.ndarray) -> np.ndarray:
        return H

    def hx(x: np.ndarray) -> np.ndarray:
        return x[:1]

    def run_ekf() -> None:
        for k in range(nl):
            x = fek.x
            s = 1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u[k]]) + b)))
            F = eye + W2 @ ((s * (1 - s))[:, None] * W1x)
            fek.x = x + W2 @ s
            fek.P = F @ fek.P @ F.T + Q
            fek.update(y[k], hj, hx)

    return run_ekf


# ---------------------------------------------------------------------------------------------
# The exported NumPy filter (nlid.export_filter)
# ---------------------------------------------------------------------------------------------


def numpy_model_source(m: dict) -> str:
    """The benchmark model as a NumPy module: what a user writes to export the filter of a
    hand-written form (the four functions, plus the optional value-and-Jacobian pairs the EKF
    then calls once per step; the same arithmetic as filterpy's hand-written predict)."""
    def lit(a: np.ndarray) -> str:
        return f"np.array({np.asarray(a).tolist()!r})"

    return f'''
import numpy as np

W1 = {lit(m["W1"])}
W1X = np.ascontiguousarray(W1[:, :{NX}])
W1U = np.ascontiguousarray(W1[:, {NX}:])
B = {lit(m["b"])}
W2 = {lit(m["W2"])}
EYE = np.eye({NX})
H = EYE[:1].copy()
D = np.zeros((1, {NU}))


def state_fcn(x, u):
    return x + W2 @ (1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u]) + B))))


def state_jacobian(x, u):
    s = 1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u]) + B)))
    ds = (s * (1.0 - s))[:, None]
    return EYE + W2 @ (ds * W1X), W2 @ (ds * W1U)


def state_fcn_and_jacobian(x, u):
    s = 1.0 / (1.0 + np.exp(-(W1 @ np.concatenate([x, u]) + B)))
    return x + W2 @ s, EYE + W2 @ ((s * (1.0 - s))[:, None] * W1X)


def measurement_fcn(x, u):
    return x[:1]


def measurement_jacobian(x, u):
    return H, D


def measurement_fcn_and_jacobian(x, u):
    return x[:1], H
'''


def exported_filter(m: dict, f: Callable, h: Callable, kind: str, folder: Path) -> object:
    """``nlid.export_filter`` of the benchmark model's form, imported."""
    src = folder / "bench_model.py"
    src.write_text(numpy_model_source(m))
    ss = nlid.StateSpaceForm(f, h, NX, m["Q"], m["R"], x0=m["x0"], P0=m["P0"], nu=NU)
    path = nlid.export_filter(ss, folder / f"bench_{kind}.py", kind, numpy_model=src)
    spec = importlib.util.spec_from_file_location(f"bench_{kind}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def online_loops(filt: object, y: np.ndarray, u: np.ndarray, nl: int
                 ) -> tuple[Callable[[], None], Callable[[], None]]:
    """Loops of ``nl`` predict + correct calls and of ``nl`` fused ``step`` calls on ``filt``."""
    def online() -> None:
        for k in range(nl):
            filt.predict(u[k])
            filt.correct(y[k], u[k])

    def fused() -> None:
        for k in range(nl):
            filt.step(y[k], u[k])

    return online, fused


def interleaved_best(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best time of each function, the functions run in turn in every repeat (so that a busy
    spell of the machine hits all of them alike)."""
    best = {k: np.inf for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t)
    return best


# ---------------------------------------------------------------------------------------------
# NumPy bootstrap particle filter (the baseline for nlid.ParticleFilter)
# ---------------------------------------------------------------------------------------------


def numpy_pf_run(m: dict, y: np.ndarray, u: np.ndarray, n: int, n_particles: int,
                 seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    W1x, W1u, b, W2 = m["W1"][:, :NX], m["W1"][:, NX:], m["b"], m["W2"]
    W1xT, W2T = np.ascontiguousarray(W1x.T), np.ascontiguousarray(W2.T)
    LqT = np.linalg.cholesky(m["Q"]).T
    r = m["R"][0, 0]
    X = m["x0"] + rng.standard_normal((n_particles, NX)) @ np.linalg.cholesky(m["P0"]).T
    logw = np.full(n_particles, -np.log(n_particles))
    out = np.empty((n, NX))
    for k in range(n):
        if k % EVERY == 0:
            e = y[k, 0] - X[:, 0]
            logw = logw - 0.5 * e * e / r
            logw -= logw.max()
            w = np.exp(logw)
            w /= w.sum()
            out[k] = w @ X
            if 1.0 / np.sum(w * w) < 0.5 * n_particles:
                idx = np.searchsorted(np.cumsum(w), rng.random(n_particles) * 1.0)
                X = X[np.minimum(idx, n_particles - 1)]
                logw = np.full(n_particles, -np.log(n_particles))
            else:
                logw = np.log(w)
        else:
            out[k] = np.exp(logw) @ X
        a = X @ W1xT + (u[k] @ W1u.T + b)
        X = X + (1.0 / (1.0 + np.exp(-a))) @ W2T + rng.standard_normal((n_particles, NX)) @ LqT
    return out



# ---------------------------------------------------------------------------------------------
# Floors: what XLA on this CPU costs for the irreducible parts of each figure
# ---------------------------------------------------------------------------------------------


def scan_us_per_step(body: Callable, carry0: object, n: int, repeats: int) -> float:
    """Microseconds per iteration of ``lax.scan(body)`` over ``n`` steps (compiled, best of)."""
    run = jax.jit(lambda c: jax.lax.scan(body, c, None, length=n))
    jax.block_until_ready(run(carry0))
    tb, _ = best_time(lambda: jax.block_until_ready(run(carry0)), repeats)
    return 1e6 * tb / n


def floors(m: dict, f: Callable, y: np.ndarray, u: np.ndarray, repeats: int,
           filterpy_rates: dict, numpy_pf_rates: dict) -> list[tuple[str, str, str]]:
    """Lower bounds on the time of each figure, measured on the parts nothing can remove.

    * EKF whole record: one scan step of only the time update every EKF must do, the model,
      its Jacobian and ``P ← F P Fᵀ + Q`` (stored).
    * Online: the two compiled step functions (predict, correct) called back to back with
      device-resident arguments, i.e. the object API minus its Python wrapper, and an empty
      compiled call with the same arguments.
    * Particle filter: one scan step of only the batched user model, the process-noise draws
      with their transform by ``L_Q`` and the weighted-mean estimate (no likelihood, resampling
      or covariance).
    """
    from nlid.filters._common import mm
    from nlid.filters._particle import gaussian_noise
    from nlid.filters._spec import value_and_jacobian

    out = []
    Q = jnp.asarray(m["Q"])
    u0 = jnp.asarray(u[0])

    def ekf_predict_only(c, _):
        # The least an EKF time update can do: f, its Jacobian (forward mode) and F P Fᵀ + Q,
        # stored, as nlid writes it; no correction, no predicted output, no status checks.
        x, P = c
        xn, F = value_and_jacobian(lambda z: f(z, u0), x, "autodiff")
        Pn = mm(mm(F, P), F.T) + Q
        return (xn, Pn), Pn

    t_cov = scan_us_per_step(ekf_predict_only, (jnp.asarray(m["x0"]), jnp.asarray(m["P0"])),
                             N_SAMPLES, repeats)
    fp_us = 1e6 / filterpy_rates["ekf"]
    out.append(("EKF: scan step of x <- f(x), F = df/dx, P <- F P F' + Q only",
                f"{t_cov:.2f} us/step",
                f"caps the EKF at {1e6 / t_cov:,.0f} steps/s = {fp_us / t_cov:.1f}x filterpy "
                f"(30x needs {fp_us / 30:.2f} us/step)"))

    nl = 2000
    for kind in ("ekf", "ukf"):
        cls = nlid.ExtendedKalmanFilter if kind == "ekf" else nlid.UnscentedKalmanFilter
        filt = cls(f, jax_functions(m)[1], m["x0"], m["P0"], m["Q"], m["R"], nu=NU)
        filt.predict(u[0])
        filt.correct(y[0], u[0])
        fp_, fc_ = filt._fn("predict"), filt._fn("correct")
        p, mf, v = filt._pflat, filt._measurement_flat(None)[1], filt._v
        ud, yud = jnp.asarray(u[0]), jnp.asarray(np.concatenate((y[0], u[0])))
        empty = jax.jit(lambda p, v, u, args: v)
        jax.block_until_ready(empty(p, v, ud, ()))

        def raw(fp_=fp_, fc_=fc_, p=p, mf=mf, v=v, ud=ud, yud=yud):
            for _ in range(nl):
                fp_(p, v, ud, ()).block_until_ready()
                fc_(p, mf, v, yud, ()).block_until_ready()

        def empty_calls(p=p, v=v, ud=ud, empty=empty):
            for _ in range(nl):
                empty(p, v, ud, ()).block_until_ready()

        tr, _ = best_time(raw, repeats)
        te, _ = best_time(empty_calls, repeats)
        out.append((f"{kind.upper()}: compiled predict + correct, no Python wrapper",
                    f"{1e6 * tr / nl:.1f} us",
                    f"(an empty compiled call: {1e6 * te / nl:.1f} us)"))

    Lq = jnp.asarray(np.linalg.cholesky(m["Q"]))
    for n_p in (1000, 10_000):
        w = jnp.full(n_p, 1.0 / n_p)

        def pf_step(c, _, n_p=n_p, w=w):
            X, key = c
            key, sub = jax.random.split(key)
            Xn = jax.vmap(lambda x: f(x, u0))(X) + gaussian_noise(sub, (n_p, NX)) @ Lq.T
            return (Xn, key), w @ Xn  # the weighted-mean estimate the NumPy filter reports too

        n_steps = 200
        t_pf = scan_us_per_step(pf_step, (jnp.zeros((n_p, NX)), jax.random.PRNGKey(0)),
                                n_steps, repeats)
        rate = n_p / t_pf
        out.append((f"PF {n_p:,}: scan step of model + noise + mean estimate only",
                    f"{rate:.2f} M/s",
                    f"= {rate * 1e6 / numpy_pf_rates[n_p]:.1f}x the NumPy filter (target 2x, "
                    "50 M/s)"))
    return out

# ---------------------------------------------------------------------------------------------



# ---------------------------------------------------------------------------------------------
# fleets: many units of the model, each with its own parameters, noise and record
# ---------------------------------------------------------------------------------------------


def fleet_models(m: dict, n_units: int, seed: int = 7) -> list[dict]:
    """Units of the model with perturbed weights, noise and initial states (identified units)."""
    rng = np.random.default_rng(seed)
    units = []
    for _ in range(n_units):
        W1 = m["W1"] * (1 + 0.05 * rng.normal(size=m["W1"].shape))
        units.append(dict(m, W1=W1, W2=-0.3 * W1[:, :NX].T,
                          b=m["b"] + 0.01 * rng.normal(size=HIDDEN),
                          Q=m["Q"] * rng.uniform(0.5, 2.0), R=m["R"] * rng.uniform(0.5, 2.0),
                          x0=0.01 * rng.normal(size=NX)))
    return units


def simulate_fleet(units: list[dict], n: int, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(units, n, 1) outputs and inputs, all units simulated together (vectorised)."""
    rng = np.random.default_rng(seed)
    B = len(units)
    W1 = np.stack([d["W1"] for d in units])
    W2 = np.stack([d["W2"] for d in units])
    b = np.stack([d["b"] for d in units])
    Lq = np.stack([np.linalg.cholesky(d["Q"]) for d in units])
    r = np.sqrt(np.array([d["R"][0, 0] for d in units]))
    U = np.sin(np.arange(n) * 0.01)[None, :, None] + 0.5 * rng.normal(size=(B, n, NU))
    Y = np.empty((B, n, NY))
    x = np.stack([d["x0"] for d in units])
    for k in range(n):
        Y[:, k, 0] = x[:, 0] + r * rng.normal(size=B)
        z = np.einsum("bij,bj->bi", W1, np.concatenate([x, U[:, k]], axis=1)) + b
        x = x + np.einsum("bij,bj->bi", W2, 1 / (1 + np.exp(-z))) \
            + np.einsum("bij,bj->bi", Lq, rng.normal(size=(B, NX)))
    return Y, U


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def fleet_floor_rate(fleet: object, U: np.ndarray, sigma_f_only: bool, repeats: int) -> float:
    """Unit-steps/s of the fleet's predict alone (or, ``sigma_f_only``, of ``f`` at the 2n+1
    sigma points alone) on one tile of units, as the fleet run computes it (vmap over the tile,
    the loop unrolled ``EVERY`` times): what the run would reach without corrections, stores or
    anything else."""
    from nlid.filters._scan import TILE

    core, nt = fleet.core, min(TILE, fleet.n_units)
    take = lambda a: a[:nt]  # noqa: E731
    params = jax.tree_util.tree_map(take, fleet.core_params)
    st0 = jax.tree_util.tree_map(take, fleet.core_state)
    args = tuple(take(a) for a in fleet.unit_args)
    us = jnp.asarray(U[:nt])
    zy, zg = jnp.zeros(fleet.ny), jnp.zeros(())

    def unit(p, s, uu, a):
        def body(s, u):
            if sigma_f_only:
                x, L = s
                D = 0.03 * L.T
                X = jnp.concatenate([x[None], x[None] + D, x[None] - D])
                Y = jax.vmap(lambda xx: core.state(xx, u, None, a))(X)
                return (Y[0], L + 1e-9 * Y[1:1 + L.shape[0]]), None
            return core.predict(p, s, u, a, zy, zg)[0], None

        # Unrolled like the fleet run's blocked scan (EVERY steps a loop iteration).
        return jax.lax.scan(body, s, uu, unroll=EVERY)[0]

    fn = jax.jit(jax.vmap(unit))
    jax.block_until_ready(fn(params, st0, us, args))
    t, _ = best_time(lambda: jax.block_until_ready(fn(params, st0, us, args)), repeats)
    return nt * us.shape[1] / t


def fleet_section(m: dict, opts: argparse.Namespace) -> None:
    """Filter-steps/s of EKF, UKF and PF fleets against filterpy's loop (one filter at a time)."""
    nb, n = opts.fleet_units, opts.fleet_samples
    units = fleet_models(m, nb)
    t0 = time.perf_counter()
    Y, U = simulate_fleet(units, n)
    print(f"\nfleet: {nb:,} units x {n:,} samples, correct every {EVERY}th "
          f"(simulated in {time.perf_counter() - t0:.1f} s); peak RSS {_peak_rss_mb():.0f} MB")
    forms = []
    for d in units:
        f, h = jax_functions(d)
        forms.append(nlid.StateSpaceForm(f=f, h=h, nx=NX, nu=NU, Q=d["Q"], R=d["R"], x0=d["x0"],
                                         P0=d["P0"]))
    rows = []
    nfp = opts.fleet_filterpy_units
    for kind in ("ekf", "ukf"):
        t0 = time.perf_counter()
        fleet = nlid.estimator(forms, kind)
        build = time.perf_counter() - t0
        rss0 = _peak_rss_mb()
        t0 = time.perf_counter()
        nlid.run_filter(fleet, (Y, U), correct_every=EVERY, store="none")
        first = time.perf_counter() - t0
        tb, _ = best_time(lambda fleet=fleet: nlid.run_filter(fleet, (Y, U), correct_every=EVERY,
                                                              store="none"), opts.repeats)
        rss_none = _peak_rss_mb()
        # Two calls: the first compiles the run that keeps histories (not the one above).
        ts, _ = best_time(lambda fleet=fleet: nlid.run_filter(fleet, (Y, U), correct_every=EVERY,
                                                              store="states"), 2)
        rss_states = _peak_rss_mb()
        # filterpy: one filter after another, on the first units (its cost is per unit).
        t0 = time.perf_counter()
        for i in range(nfp):
            if kind == "ekf":
                filterpy_ekf_run(units[i], Y[i], U[i], n)
            else:
                filterpy_ukf_run(units[i], Y[i], U[i], n, 1e-3)
        tfp = (time.perf_counter() - t0) / nfp * nb  # extrapolated to the whole fleet
        ours, theirs = nb * n / tb, nb * n / tfp
        rows.append((f"{kind.upper()} fleet, store='none'", f"{ours:,.0f}", f"{theirs:,.0f}",
                     f"{ours / theirs:.0f}x"))
        rows.append((f"{kind.upper()} fleet, store='states'", f"{nb * n / ts:,.0f}", "",
                     f"{tfp / ts:.0f}x"))
        # The EKF's floor: its predict alone; the UKF's: f at its sigma points alone (its whole
        # predict measured this way came out below the fleet run itself, so it is no floor).
        fl = fleet_floor_rate(fleet, U, kind == "ukf", opts.repeats)
        what = "predict alone" if kind == "ekf" else f"f at the {2 * NX + 1} sigma points alone"
        rows.append((f"  floor: {kind.upper()} {what}", f"{fl:,.0f}", "", f"{fl / theirs:.0f}x"))
        print(f"  {kind}: build {build:.1f} s, first run (compile) {first:.1f} s; peak RSS "
              f"{rss0:.0f} MB before, {rss_none:.0f} MB after store='none', {rss_states:.0f} MB "
              f"after store='states' (states + predictions: "
              f"{2 * nb * n * NX * 8 / 1e6:,.0f} MB; store='all' would add "
              f"{2 * nb * n * NX * NX * 8 / 1e9:.1f} GB of covariances)")
    # PF fleet: a smaller fleet (the particle filter's cost is per particle).
    npu, npn, npp = opts.fleet_pf_units, min(n, opts.fleet_pf_samples), opts.fleet_pf_particles
    pfleet = nlid.estimator(forms[:npu], "pf", n_particles=npp, key=0)
    Ys, Us = Y[:npu, :npn], U[:npu, :npn]
    nlid.run_filter(pfleet, (Ys, Us), correct_every=EVERY, store="none")
    tp, _ = best_time(lambda: nlid.run_filter(pfleet, (Ys, Us), correct_every=EVERY,
                                              store="none"), opts.repeats)
    one = nlid.estimator(forms[0], "pf", n_particles=npp, key=0)
    nlid.run_filter(one, (Ys[0], Us[0]), correct_every=EVERY, store="none")
    t1, _ = best_time(lambda: nlid.run_filter(one, (Ys[0], Us[0]), correct_every=EVERY,
                                              store="none"), opts.repeats)
    rows.append((f"PF fleet {npu} units x {npp} particles", f"{npu * npn / tp:,.0f}",
                 f"{npn / t1:,.0f}", f"{npu * t1 / tp:.1f}x  (baseline: nlid's PF, one unit "
                 f"at a time; {npu * npn * npp / tp / 1e6:.1f} M particle-steps/s)"))
    w = [max(len(r[i]) for r in rows + [("", "nlid", "filterpy")]) for i in range(3)]
    print(f"{'filter-steps/s':{w[0]}}  {'nlid':>{w[1]}}  {'filterpy':>{w[2]}}  ratio")
    for r in rows:
        print(f"{r[0]:{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]}")
    print(f"filterpy: its loop over the first {nfp} unit(s), timed in this run and extrapolated "
          f"per unit to {nb:,} units; PF fleet on {npn:,} samples. Floors: the named part of a "
          "step alone, every sample, on one tile of units as the fleet run batches them.")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5,
                    help="timing repeats; the best is reported (the machine's noise is one-sided)")
    ap.add_argument("--no-floors", action="store_true", help="skip the table of measured floors")
    ap.add_argument("--filterpy-samples", type=int, default=4000,
                    help="samples of the record timed for filterpy (its rate is per step)")
    ap.add_argument("--pf-samples", type=int, default=500)
    ap.add_argument("--latency-steps", type=int, default=3000)
    ap.add_argument("--async-dispatch", action="store_true",
                    help="keep JAX's asynchronous CPU dispatch (default: synchronous, which "
                         "removes a thread hand-off per call and is what low-latency online "
                         "use should configure; it does not change the whole-record runs)")
    ap.add_argument("--fleet-only", action="store_true", help="run only the fleet section")
    ap.add_argument("--no-fleet", action="store_true", help="skip the fleet section")
    ap.add_argument("--fleet-units", type=int, default=1000)
    ap.add_argument("--fleet-samples", type=int, default=2000)
    ap.add_argument("--fleet-filterpy-units", type=int, default=2,
                    help="units run through filterpy (its time is extrapolated per unit)")
    ap.add_argument("--fleet-pf-units", type=int, default=100)
    ap.add_argument("--fleet-pf-samples", type=int, default=500)
    ap.add_argument("--fleet-pf-particles", type=int, default=200)
    opts = ap.parse_args()
    if not opts.async_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)

    m = make_model()
    if opts.fleet_only:
        fleet_section(m, opts)
        return
    f, h = jax_functions(m)
    y, u = simulate(m, N_SAMPLES)
    data = (y, u)
    rows: list[tuple[str, str, str, str]] = []

    def add(name: str, ours: float, theirs: float | None, unit: str, note: str = "") -> None:
        ratio = "" if theirs is None else f"{ours / theirs:.1f}x"
        rows.append((name, f"{ours:,.0f} {unit}",
                     "" if theirs is None else f"{theirs:,.0f} {unit}", ratio + note))

    # --- whole-record throughput --------------------------------------------------------------
    nf = opts.filterpy_samples
    results = {}
    fp_rates: dict[str, float] = {}
    np_pf_rates: dict[int, float] = {}
    for kind in ("ekf", "ukf"):
        cls = nlid.ExtendedKalmanFilter if kind == "ekf" else nlid.UnscentedKalmanFilter
        filt = cls(f, h, m["x0"], m["P0"], m["Q"], m["R"], nu=NU)
        t0 = time.perf_counter()
        res = nlid.run_filter(filt, data, correct_every=EVERY)
        compile_s = time.perf_counter() - t0
        tb, ts = best_time(lambda filt=filt: nlid.run_filter(filt, data, correct_every=EVERY),
                           opts.repeats)
        results[kind] = res
        ours = N_SAMPLES / tb
        nlid.run_filter(filt, data, correct_every=EVERY, store_covariances=False)
        tnc, _ = best_time(lambda filt=filt: nlid.run_filter(filt, data, correct_every=EVERY,
                                                             store_covariances=False),
                           opts.repeats)
        if kind == "ekf":
            tf, _ = best_time(lambda: filterpy_ekf_run(m, y, u, nf), max(1, opts.repeats - 1))
            ref = filterpy_ekf_run(m, y, u, 200)
            diff = np.max(np.abs(ref - res.states[:200]))
        else:
            tf, _ = best_time(lambda: filterpy_ukf_run(m, y, u, nf, 1e-3),
                              max(1, opts.repeats - 1))
            ref = filterpy_ukf_run(m, y, u, 200, 1e-3)
            diff = np.max(np.abs(ref - res.states[:200]))
        fp_rates[kind] = nf / tf
        add(f"{kind.upper()} run_filter, 20k samples, M=10", ours, nf / tf, "steps/s",
            f"  (range {N_SAMPLES / max(ts):,.0f}-{ours:,.0f}; without storing the covariances "
            f"{N_SAMPLES / tnc:,.0f} = {nf / tf and (N_SAMPLES / tnc) / (nf / tf):.1f}x; first "
            f"call incl. compile {compile_s:.1f} s; max |x - filterpy| = {diff:.1e})")

    # --- online latency -----------------------------------------------------------------------
    nl = opts.latency_steps
    for kind in ("ekf", "ukf"):
        cls = nlid.ExtendedKalmanFilter if kind == "ekf" else nlid.UnscentedKalmanFilter
        filt = cls(f, h, m["x0"], m["P0"], m["Q"], m["R"], nu=NU)
        filt.correct(y[0], u[0])
        filt.predict(u[0])
        filt.step(y[0], u[0])

        online, fused = online_loops(filt, y, u, nl)
        to, tos = best_time(online, opts.repeats)
        tfu, _ = best_time(fused, opts.repeats)
        tfp, _ = best_time(filterpy_online(m, y, u, nl, kind), max(1, opts.repeats - 1))
        us, ufp = 1e6 * to / nl, 1e6 * tfp / nl
        rows.append((f"{kind.upper()} online predict+correct (object API)", f"{us:.1f} us",
                     f"{ufp:.1f} us", f"{ufp / us:.1f}x faster  (range {1e6 * to / nl:.1f}-"
                     f"{1e6 * max(tos) / nl:.1f} us; fused step(): {1e6 * tfu / nl:.1f} us)"))

    # --- the exported NumPy filter, online ------------------------------------------------------
    n_check = 2000
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("ekf", "ukf"):
            mod = exported_filter(m, f, h, kind, Path(tmp))
            cls = mod.ExportedEKF if kind == "ekf" else mod.ExportedUKF
            ex_online, ex_step = online_loops(cls(), y, u, nl)
            tb = interleaved_best({"online": ex_online, "step": ex_step,
                                   "filterpy": filterpy_online(m, y, u, nl, kind)},
                                  opts.repeats)
            run = mod.run_filter(y[:n_check], u[:n_check], EVERY)
            diff = np.max(np.abs(run.states - results[kind].states[:n_check]))
            us, ufp = 1e6 * tb["online"] / nl, 1e6 * tb["filterpy"] / nl
            rows.append((f"{kind.upper()} online predict+correct (exported NumPy)", f"{us:.1f} us",
                         f"{ufp:.1f} us", f"{ufp / us:.2f}x faster  (fused step(): "
                         f"{1e6 * tb['step'] / nl:.1f} us; max |x - run_filter| over "
                         f"{n_check:,} samples = {diff:.1e})"))

    # --- particle filter ----------------------------------------------------------------------
    npf = opts.pf_samples
    dpf = (y[:npf], u[:npf])
    for n_p in (1000, 10_000):
        pf = nlid.ParticleFilter.gaussian(f, h, m["x0"], m["P0"], m["Q"], m["R"], n_particles=n_p,
                                          key=0, nu=NU)
        nlid.run_filter(pf, dpf, correct_every=EVERY)
        tb, ts = best_time(lambda pf=pf: nlid.run_filter(pf, dpf, correct_every=EVERY),
                           opts.repeats)
        pf_nc = nlid.ParticleFilter.gaussian(f, h, m["x0"], m["P0"], m["Q"], m["R"],
                                             n_particles=n_p, key=0, nu=NU, covariance=False)
        nlid.run_filter(pf_nc, dpf, correct_every=EVERY, store_covariances=False)
        tnc, _ = best_time(lambda pf=pf_nc: nlid.run_filter(pf, dpf, correct_every=EVERY,
                                                            store_covariances=False),
                           opts.repeats)
        tn, _ = best_time(lambda n_p=n_p: numpy_pf_run(m, y, u, npf, n_p), opts.repeats)
        np_pf_rates[n_p] = n_p * npf / tn
        ours, theirs = n_p * npf / tb, n_p * npf / tn
        rows.append((f"PF {n_p:,} particles, particle-steps/s", f"{ours / 1e6:.2f} M",
                     f"{theirs / 1e6:.2f} M", f"{ours / theirs:.1f}x"
                     + f"  (range {n_p * npf / max(ts) / 1e6:.2f}-{ours / 1e6:.2f} M; without the "
                     f"covariance: {n_p * npf / tnc / 1e6:.2f} M = {tn / tnc:.1f}x)"))

    # The particle filters need 14 Gaussian draws per particle-step; report the raw generators.
    n_draw = 1_400_000
    key = jax.random.PRNGKey(0)
    normal = jax.jit(lambda k: jnp.sum(jax.random.normal(k, (n_draw,))))
    normal(key).block_until_ready()
    tj, _ = best_time(lambda: normal(key).block_until_ready(), opts.repeats)
    gen = np.random.default_rng(0)
    tnp, _ = best_time(lambda: gen.standard_normal(n_draw), opts.repeats)
    rows.append(("Gaussian draws/s (jax threefry | numpy)", f"{n_draw / tj / 1e6:.0f} M",
                 f"{n_draw / tnp / 1e6:.0f} M", f"{tnp / tj:.1f}x"))
    from nlid.filters._particle import gaussian_noise

    pf_normal = jax.jit(lambda k: jnp.sum(gaussian_noise(k, (n_draw,))))
    pf_normal(key).block_until_ready()
    tg, _ = best_time(lambda: pf_normal(key).block_until_ready(), opts.repeats)
    rows.append(("Gaussian draws/s (nlid PF generator | numpy)", f"{n_draw / tg / 1e6:.0f} M",
                 f"{n_draw / tnp / 1e6:.0f} M", f"{tnp / tg:.1f}x  (bound on PF particle-"
                 f"steps/s from the noise alone: draws/s / {NX} = {n_draw / tg / NX / 1e6:.1f} M)"))

    w = [max(len(r[i]) for r in rows + [("", "nlid", "baseline", "ratio")]) for i in range(3)]
    print(f"\nnlid filter benchmark: {NX} states, {NU} input, {NY} output, {N_SAMPLES:,} samples, "
          f"correct every {EVERY}th; jax {jax.__version__}, {jax.devices()[0].platform}, "
          f"{'async' if opts.async_dispatch else 'synchronous'} CPU dispatch")
    print(f"{'':{w[0]}}  {'nlid':>{w[1]}}  {'baseline':>{w[2]}}  ratio")
    for r in rows:
        print(f"{r[0]:{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]}")
    print("baselines: filterpy EKF/UKF (alpha=1e-3) timed on the first "
          f"{nf:,} samples; NumPy bootstrap PF on the first {npf:,}.")
    if not opts.no_floors:
        fl = floors(m, f, y, u, opts.repeats, fp_rates, np_pf_rates)
        w = [max(len(r[i]) for r in fl) for i in range(2)]
        print("\nmeasured floors (the parts of each figure that no filter code can remove):")
        for r in fl:
            print(f"{r[0]:{w[0]}}  {r[1]:>{w[1]}}  {r[2]}")

    if not opts.no_fleet:
        fleet_section(m, opts)


if __name__ == "__main__":
    main()

"""Encoder neural state space (``nlid.nlssest_io``) on the cascaded tanks and EMPS benchmarks.

Each benchmark's training record is the only data the fit sees: its last 20 % is the validation
tail that chooses the weights (and the start); the test record is simulated once at the end. The
settings below were chosen on the training record's validation tail only. Scores as the
benchmarks define them (test RMSE of the free run; tanks after 50 samples, EMPS after 20), with
the encoder window inside the unscored opening samples.

``--torch`` trains the same model with the same loss (the same sections, batch size, weights
and Adam settings; the loss of one batch is printed by both to show it) in a plain PyTorch loop
(float64, CPU, one thread, a Python loop over the horizon) in the same run: both time the same
number of updates (nlid's compiled epoch called on that many batches, after compiling) and the
table scales them to an epoch.

Data: ``../shared/data`` relative to the project root (or ``$NLID_SHARED_DATA``).

Usage::

    python benchmarks/nss_io.py                   # both benchmarks
    python benchmarks/nss_io.py --only tanks      # one of them
    python benchmarks/nss_io.py --torch --skip-fit      # the timing comparison only
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import nlid

ROOT = Path(__file__).resolve().parents[1]

# Settings per benchmark (chosen on the validation tail of the training record).
CONFIGS = {
    # slow dynamics (time constants of minutes, Ts = 4 s): continuous time with tau = 40 s keeps
    # the per-sample increments of order 0.1 instead of tiny residuals
    "tanks": dict(nx=2, encoder_lags=(20, 20), horizon=100, batch_size=32, epochs=300,
                  learning_rate=2e-3, n_starts=3, continuous=True, method="rk4",
                  time_scale=40.0, networks=((16, 16), (16, 16), (16, 16))),
    # position = integral of the velocity: an output integrator, and long sections (2 s) so
    # that the loss sees the drift of the integrated velocity
    "emps": dict(nx=2, encoder_lags=(20, 20), horizon=2000, batch_size=16, epochs=2,
                 learning_rate=2e-3, n_starts=1, output_integrator=True,
                 networks=((32, 32), (32, 32), (32, 32))),
}
PUBLISHED = {"tanks": "0.191 V grey box; 0.306 V CT neural SS; 0.588 V linear",
             "emps": "2.64 mm dynoNet; 4.61 mm CT neural SS; 5.53 mm linear"}
UNIT = {"tanks": (1.0, "V"), "emps": (1e3, "mm")}


def data_folder() -> Path:
    env = os.environ.get("NLID_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def load(bench: str) -> tuple[nlid.IOData, nlid.IOData]:
    folder = data_folder()
    if bench == "tanks":
        return nlid.datasets.cascaded_tanks(folder / "cascaded_tanks")
    return nlid.datasets.emps(folder / "emps")


def fit_kwargs(cfg: dict, train: nlid.IOData) -> dict:
    kw = {k: v for k, v in cfg.items() if k not in ("nx", "networks", "select_on_training")}
    if cfg.get("select_on_training"):
        # all of the training record is trained on, and its own free run chooses the weights
        kw["validation"] = train
    nets = [nlid.MLP(list(n), "tanh") for n in cfg["networks"]]
    kw.update(state_network=nets[0], output_network=nets[1], encoder_network=nets[2])
    return kw


def run(bench: str, key: int, progress: bool) -> dict:
    train, test = load(bench)
    cfg = CONFIGS[bench]
    t0 = time.perf_counter()
    m = nlid.nlssest_io(train, cfg["nx"], key=key, progress=progress, **fit_kwargs(cfg, train))
    elapsed = time.perf_counter() - t0
    scale, _ = UNIT[bench]
    n_val = 0 if cfg.get("select_on_training") else int(round(0.2 * train.N))
    tr, va = train[: train.N - n_val], train[train.N - n_val:] if n_val else train
    k = test.score_from
    out = {"model": m, "time": elapsed}
    for label, d in (("train", tr), ("val", va), ("test", test)):
        y = m.simulate(d).y
        out[label] = scale * float(nlid.rmse(d.y[k:], y[k:])[0])
    return out


# --------------------------------------------------------------------------- PyTorch
def torch_update_time(m: nlid.EncoderStateSpace, train: nlid.IOData, cfg: dict, n: int,
                      key: int) -> tuple[float, list[float]]:
    """Seconds per update of the same model, loss and batch size in a plain PyTorch loop."""
    import torch

    from nlid.nss._encoder_model import INTEGRATORS

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    c = m.core
    y = (train.y - m.y_mean) / m.y_std
    u = (train.u - m.u_mean) / m.u_std
    Y, U = torch.tensor(y), torch.tensor(u)
    T, na, nb = cfg["horizon"], c.na, c.nb
    starts = np.arange(max(na, nb), len(y) - T + 1)
    bsz = min(cfg["batch_size"], starts.size)
    W: dict[str, torch.Tensor] = {}
    for k in ("A", "B", "C", "E"):
        W[k] = torch.tensor(np.asarray(getattr(c, k)), requires_grad=True)
    for label in ("state", "output", "encoder"):
        net = getattr(c, f"{label}_net")
        for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            W[f"{label}W{i}"] = torch.tensor(np.asarray(w), requires_grad=True)
            W[f"{label}b{i}"] = torch.tensor(np.asarray(b), requires_grad=True)
    nl = {label: len(getattr(c, f"{label}_net").weights) for label in ("state", "output",
                                                                       "encoder")}

    def mlp(label: str, z: torch.Tensor) -> torch.Tensor:
        for i in range(nl[label] - 1):
            z = torch.tanh(z @ W[f"{label}W{i}"].T + W[f"{label}b{i}"])
        i = nl[label] - 1
        return z @ W[f"{label}W{i}"].T + W[f"{label}b{i}"]

    def omap(x: torch.Tensor) -> torch.Tensor:
        return x @ W["C"].T + mlp("output", x)

    def field(z: torch.Tensor, ut: torch.Tensor) -> torch.Tensor:
        x = z[:, : c.nx]
        dx = x @ W["A"].T + ut @ W["B"].T + mlp("state", torch.cat([x, ut], dim=1))
        if c.integrator:
            return torch.cat([dx, c.increment_scale * omap(x)], dim=1)
        return dx

    a_lower, b_rk = INTEGRATORS[c.method]

    def step(z: torch.Tensor, ut: torch.Tensor) -> torch.Tensor:
        if not c.continuous:
            return z + field(z, ut)
        h = float(train.Ts) / c.time_scale / c.substeps
        for _ in range(c.substeps):
            ks: list[torch.Tensor] = []
            for i in range(len(b_rk)):
                zi = z
                for j, a in enumerate(a_lower[i - 1] if i else ()):
                    if a:
                        zi = zi + a * ks[j]
                ks.append(h * field(zi, ut))
            z = z + sum(bi * k for bi, k in zip(b_rk, ks, strict=True))
        return z

    def loss_fn(idx: np.ndarray) -> torch.Tensor:
        ii = torch.tensor(idx)
        up = torch.stack([U[ii - nb + j] for j in range(nb)], dim=1).reshape(len(idx), -1)
        yp = torch.stack([Y[ii - na + j] for j in range(na)], dim=1)
        w = torch.cat([up, yp.reshape(len(idx), -1)], dim=1)
        z = w @ W["E"].T + mlp("encoder", w)
        if c.integrator:
            z = torch.cat([z[:, : c.nx], z[:, c.nx:] + yp[:, -1]], dim=1)
        err = 0.0
        for t in range(T):
            ut = U[ii + t]
            yhat = z[:, c.nx:] if c.integrator else omap(z[:, : c.nx])
            err = err + ((yhat - Y[ii + t]) ** 2).mean()
            z = step(z, ut)
        return err / T

    # The same loss as nlid's on one batch (a check that both loops train the same thing).
    import equinox as eqx
    import jax.numpy as jnp

    from nlid.nss._encoder_estimate import section_loss

    probe = starts[:: max(1, starts.size // 64)][:64]
    params, static = eqx.partition(c, eqx.is_inexact_array)
    same = (float(loss_fn(probe).detach()),
            float(section_loss(params, static, jnp.asarray(y), jnp.asarray(u),
                               jnp.asarray(probe), T, float(train.Ts))))
    print(f"  loss of one batch: PyTorch {same[0]:.12g}, nlid {same[1]:.12g}")
    opt = torch.optim.Adam(list(W.values()), lr=cfg["learning_rate"])
    idx = np.random.default_rng(key).choice(starts, (n, bsz))
    hist = []
    t0 = time.perf_counter()
    for b in range(n):
        opt.zero_grad()
        loss = loss_fn(idx[b])
        loss.backward()
        opt.step()
        hist.append(float(loss.detach()))
    return (time.perf_counter() - t0) / n, hist


def nlid_update_time(m: nlid.EncoderStateSpace, train: nlid.IOData, cfg: dict, n: int,
                     key: int) -> float:
    """Seconds per update of nlid's compiled epoch (``n`` updates, compiled beforehand)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from nlid.nss._encoder_estimate import _make_epoch

    c = m.core
    params, static = eqx.partition(c, eqx.is_inexact_array)
    opt, epoch = _make_epoch(static, ("cosine", cfg["learning_rate"], 10 * n),
                             min(cfg["batch_size"], train.N), cfg["horizon"], float(train.Ts))
    Y = jnp.asarray((train.y - m.y_mean) / m.y_std)
    U = jnp.asarray((train.u - m.u_mean) / m.u_std)
    starts = np.arange(m.n_window, train.N - cfg["horizon"] + 1)
    bsz = min(cfg["batch_size"], starts.size)
    idx = jnp.asarray(np.random.default_rng(key).choice(starts, (n, bsz)).astype(np.int32))
    state = opt.init(params)
    jax.block_until_ready(epoch(params, state, Y, U, idx))  # compiles
    t0 = time.perf_counter()
    jax.block_until_ready(epoch(params, state, Y, U, idx))
    return (time.perf_counter() - t0) / n


def long_record_time(key: int) -> None:
    """The default budget: ``nlssest_io`` with its defaults on a 100,000-sample record."""
    train, _ = load("emps")
    parts = [train[i * 6250:(i + 1) * 6250] for i in range(train.N // 6250)]
    big = nlid.merge(*(parts * 6)[:16])  # 16 experiments of 6,250 samples: 100,000 samples
    t0 = time.perf_counter()
    m = nlid.nlssest_io(big, 2, key=key, output_integrator=True, progress=False)
    el = time.perf_counter() - t0
    print(f"\ndefault budget: {big.n_experiments} experiments, {sum(y.shape[0] for y in big.ys)} "
          f"samples, {len(m.training_history['train_loss'])} epochs "
          f"({m.report.iterations} updates) in {el:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=sorted(CONFIGS))
    ap.add_argument("--key", type=int, default=0)
    ap.add_argument("--torch", action="store_true", help="time a PyTorch loop of the same model")
    ap.add_argument("--torch-updates", type=int, default=10,
                    help="updates timed in each loop (scaled to an epoch)")
    ap.add_argument("--skip-fit", action="store_true", help="only the timing comparison")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--long", action="store_true",
                    help="time the default settings on a 100,000-sample record")
    args = ap.parse_args()
    benches = [args.only] if args.only else sorted(CONFIGS, reverse=True)
    if not data_folder().is_dir():
        print(f"benchmark data folder {data_folder()} not found; nothing to run")
        return
    rows = []
    for b in benches:
        if args.skip_fit:
            continue
        r = run(b, args.key, args.progress)
        rep = r["model"].report
        best = "" if rep.best_start is None else f", start {rep.best_start} of {len(rep.starts)}"
        print(f"{b}: trained in {r['time']:.0f} s ({rep.termination}{best})")
        rows.append((b, r))
    if rows:
        print("\n| benchmark | train RMSE | val RMSE | test RMSE | fit time | published |")
        print("|---|---|---|---|---|---|")
        for b, r in rows:
            unit = UNIT[b][1]
            print(f"| {b} | {r['train']:.3f} {unit} | {r['val']:.3f} {unit} | "
                  f"**{r['test']:.3f} {unit}** | {r['time']:.0f} s | {PUBLISHED[b]} |")
    if args.long:
        long_record_time(args.key)
    if args.torch:
        print("\n| benchmark | updates per epoch | nlid s/epoch | PyTorch s/epoch | ratio |")
        print("|---|---|---|---|---|")
        for b in benches:
            train, _ = load(b)
            train = train[: train.N - int(round(0.2 * train.N))]  # both loops: the same sections
            cfg = CONFIGS[b]
            kw = fit_kwargs(cfg, train)
            kw.update(epochs=1, n_starts=1, validation_fraction=0.0, validation=None)
            m = nlid.nlssest_io(train, cfg["nx"], key=args.key, progress=False, **kw)
            n_sec = train.N - cfg["horizon"] + 1 - m.n_window
            per_epoch = n_sec // min(cfg["batch_size"], n_sec)
            t_torch, _ = torch_update_time(m, train, cfg, args.torch_updates, args.key)
            t_nlid = nlid_update_time(m, train, cfg, args.torch_updates, args.key)
            print(f"| {b} | {per_epoch} | {t_nlid * per_epoch:.2f} | {t_torch * per_epoch:.2f} "
                  f"| {t_torch / t_nlid:.1f}x |")


if __name__ == "__main__":
    main()

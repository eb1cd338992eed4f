"""Black-box nonlinear ARX models on two real benchmarks: cascaded tanks and EMPS.

Data: ``../shared/data`` relative to the project root (or ``$NLID_SHARED_DATA``), read with
``nlid.datasets.cascaded_tanks`` / ``nlid.datasets.emps``; the script stops with a message when the
folder is absent. Scoring (data README): cascaded tanks, RMSE of the free-run simulation of the
test record (Val) after its first 50 samples; EMPS, RMSE of the simulated position ``qm`` of the
test record (DATA_EMPS_PULSES) after its first 20 samples.

Initial state of every simulation (hold-out and test alike): the test records start from unknown
states, so the model's initial state is estimated (``simulate(..., x0="estimate")``) from the
*unscored* opening samples only (the first 50 / 20; the outputs after them are masked as missing),
and the simulation then runs free over the whole record.

Model selection never looks at the test record. Every candidate structure is scored by a two-fold
blocked cross-validation inside the training record: fit on the first half and simulate the
second, fit on the second half and simulate the first (each hold-out scored as the test is: state
from its first 50 / 20 samples, RMSE after them); the candidate with the lowest mean hold-out RMSE
is re-estimated on the whole training record, and only that model is simulated on the test record.
A second rule, reported beside it, is Akaike's final prediction error (FPE) of the same scored
simulation on the whole training record, ``V (1 + p/N) / (1 - p/N)``: the textbook criterion
for a long record and a few parameters (EMPS: 24,841 samples, at most 23 parameters), doubtful
for a short one (tanks: 1,024 samples, up to 87 parameters). Neither rule sees the test record.

* Cascaded tanks: NLARX on lagged level and pump voltage (optionally sqrt of the level, the
  outflow law), simulation focus, LM, output limited to the sensor range 0-10 V; small
  networks unpenalised, a ten-unit network with a penalty ``λ‖θ‖²`` over a grid of λ.
* EMPS: the position is the integral of the velocity, so one family of NLARX models the velocity
  ``v(t) = (qm(t) - qm(t-1)) / Ts`` (the position difference) from the force, with simulation
  focus on v; the simulated position is ``qm(0) + Ts * cumsum(v_sim)``. Regressors: v(t-1),
  F(t-1) and optionally ``tanh(v(t-1) / 5 mm/s)`` (a smooth sign, the shape of Coulomb friction);
  output function linear or a sigmoid network (a nonlinearity in velocity and force). The other
  family models the position itself (qm(t-1), qm(t-2), F(t-1), optionally the same smooth sign of
  the velocity) with simulation focus on the position, the scored signal.

Usage (from the project root)::

    python benchmarks/real_benchmarks.py            # the chosen models of both rules (~6 min)
    python benchmarks/real_benchmarks.py --search   # the whole candidate search first (~40 min)
    python benchmarks/real_benchmarks.py --only emps
    python benchmarks/real_benchmarks.py --only tanks --spread 5   # λ x keys diagnostic
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

import nlid

ROOT = Path(__file__).resolve().parents[1]
TS_EMPS = 1e-3
# A sigmoid network's fit depends on its random start (on EMPS the simulation RMSE of four keys
# spread from 0.6 to 5.8 mm on the training record), so every sigmoid candidate is the best of
# this many starts by its training cost (``nlarx(n_starts=, key=0)``), inside each fold too.
N_STARTS = 4
PUBLISHED = {"tanks": "0.191 V (grey box); 0.306 V (neural CT state space)",
             "emps": "2.64 mm (dynoNet); 4.61 mm (neural CT state space)"}


def data_dir() -> Path:
    env = os.environ.get("NLID_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


# --------------------------------------------------------------------------- shared helpers
def _masked(d: nlid.IOData, k: int) -> nlid.IOData:
    """``d`` with the outputs after sample ``k`` marked missing (for the initial state)."""
    y = d.y.copy()
    y[k:] = np.nan
    return nlid.IOData(y, d.u, d.Ts, missing="keep", output_names=d.output_names,
                       input_names=d.input_names)


def sim_from_opening(m: nlid.NonlinearARX, d: nlid.IOData, skip: int) -> np.ndarray:
    """Free run over ``d`` from the state estimated on its first ``skip`` samples."""
    return np.asarray(m.simulate(_masked(d, skip), x0="estimate").y[:, 0])


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    r = float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))
    return r if np.isfinite(r) else np.inf


def folds(d: nlid.IOData) -> list[tuple[nlid.IOData, nlid.IOData]]:
    """Two blocked folds of the training record: each half fitted, the other half held out.

    Halves rather than 75/25 folds: the score is a free run over a whole test record, and the
    error of a simulation grows with its length (the EMPS position integrates every velocity
    error; a tanks record needs several overflow events), so the hold-out is made as long as
    the fitted part allows.
    """
    n = d.N // 2
    return [(d[:n], d[n:]), (d[n:], d[:n])]


@dataclass
class Candidate:
    label: str
    fit: Callable[[nlid.IOData], Any]          # training IOData -> model
    score: Callable[[Any, nlid.IOData], float]  # (model, record) -> RMSE in the benchmark's unit


def cross_validate(c: Candidate, train: nlid.IOData) -> list[float]:
    out = []
    for fit_part, hold in folds(train):
        try:
            out.append(c.score(c.fit(fit_part), hold))
        except (ValueError, FloatingPointError):
            out.append(np.inf)
    return out


# --------------------------------------------------------------------------- cascaded tanks
def tanks_candidate(na: int, nb: int, use_sqrt: bool, fcn: str, lam: float = 0.0,
                    key: int = 0, n_starts: int | None = None) -> Candidate:
    """NLARX of the tank-2 level; ``lam`` > 0 adds ``lam ‖θ‖²`` to the simulation loss.

    The record has 1,024 samples: a ten-unit sigmoid network fits the training record to
    0.13-0.17 V and simulates the test record anywhere from 0.36 to 5.7 V depending on its start;
    the penalty on the parameters (``nlarx(regularization=lam)``) is what makes the larger
    network generalise. A penalised candidate is one search from nlarx's own start
    (``init="auto"``: the one-step fit or the linear output-error model with the network at
    zero, whichever simulates better): random starts reach training errors of 0.06-0.09 V and
    mean 2-fold hold-out errors of 3.5-5.2 V, so the best of several by training cost picks
    the most overfitted.
    """
    yn, un = "Tank 2 level", "Pump voltage"
    regs: list[Any] = [nlid.LinearRegressor([yn, un], [list(range(1, na + 1)),
                                                       list(range(1, nb + 1))])]
    if use_sqrt:
        # sqrt(|y| + 0.1): the outflow law, differentiable where the level reaches 0
        regs.append(nlid.CustomRegressor([yn], [list(range(1, na + 1))],
                                         lambda y: jnp.sqrt(jnp.abs(y) + 0.1), name="sqrt"))
    makers = {"sig3": lambda: nlid.SigmoidNetwork(3), "sig5": lambda: nlid.SigmoidNetwork(5),
              "sig10": lambda: nlid.SigmoidNetwork(10), "wav3": lambda: nlid.WaveletNetwork(3)}
    starts = n_starts if n_starts is not None else (
        N_STARTS if fcn.startswith("sig") and lam == 0 else 1)

    def fit(d: nlid.IOData) -> nlid.NonlinearARX:
        # The level sensor reads 0 ... 10 V and saturates at 10 V (overflow): prior knowledge of
        # the sensor, not fitted.
        return nlid.nlarx(d, regs, makers[fcn](), focus="simulation", search="lm", max_iter=50,
                          key=key, output_limits=(0.0, 10.0), progress=False,
                          n_starts=starts,
                          regularization=lam if lam > 0 else None)

    def score(m: nlid.NonlinearARX, d: nlid.IOData) -> float:
        return _rmse(d.y[50:, 0], sim_from_opening(m, d, 50)[50:])

    label = f"NLARX lin({na},{nb}){' + sqrt(y)' if use_sqrt else ''}, {fcn}"
    if lam > 0:
        label += f", λ = {lam:g}"
    if starts > 1:
        label += f" best of {starts} starts"
    elif fcn.startswith("sig"):
        label += ", one start"
    return Candidate(label + ", sim. focus, limits 0-10 V", fit, score)


def tanks_search_space() -> list[Candidate]:
    out = []
    for na, nb in ((2, 2), (2, 3)):
        for use_sqrt in (False, True):
            for fcn in ("sig3", "sig5", "wav3"):
                out.append(tanks_candidate(na, nb, use_sqrt, fcn))
    for lam in TANKS_LAMBDAS:
        out.append(tanks_candidate(2, 2, True, "sig10", lam))
    return out


# The penalties tried on the ten-unit network (the loss is the mean squared simulation error in
# V², about 0.04 at the fits reached, so these span 0.03 % to 3 % of it per unit ‖θ‖²).
TANKS_LAMBDAS = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)


# The winners of ``--search`` (2-fold CV on the halves of the training record).
TANKS_CHOSEN = {"cv": dict(na=2, nb=2, use_sqrt=True, fcn="sig10", lam=3e-5),
                "fpe": dict(na=2, nb=2, use_sqrt=True, fcn="sig5")}


# --------------------------------------------------------------------------- EMPS
def velocity_data(d: nlid.IOData) -> nlid.IOData:
    """v(t) = (qm(t) - qm(t-1)) / Ts against the force F(t), t = 1 ... N-1."""
    v = np.diff(d.y[:, 0]) / TS_EMPS
    return nlid.IOData(v, d.u[1:, 0], TS_EMPS, output_names=["v"], input_names=["F"])


def emps_position(m: nlid.NonlinearARX, d: nlid.IOData, skip: int = 20) -> np.ndarray:
    """Simulated position: measured qm(0) plus the integral of the simulated velocity."""
    vs = sim_from_opening(m, velocity_data(d), skip)
    q0 = float(d.y[0, 0])
    return np.concatenate([[q0], q0 + TS_EMPS * np.cumsum(vs)])


def emps_candidate(friction: bool, fcn: str, nv: int = 1, nf: int = 1) -> Candidate:
    regs: list[Any] = [nlid.LinearRegressor(["v", "F"], [list(range(1, nv + 1)),
                                                         list(range(1, nf + 1))])]
    if friction:
        # smooth sign of the velocity (width 5 mm/s): the shape of Coulomb friction
        regs.append(nlid.CustomRegressor(["v"], [[1]], lambda v: jnp.tanh(v / 0.005),
                                         name="tanh_v"))
    makers = {"linear": lambda: nlid.LinearFcn(), "sig3": lambda: nlid.SigmoidNetwork(3)}

    def fit(d: nlid.IOData) -> nlid.NonlinearARX:
        return nlid.nlarx(velocity_data(d), regs, makers[fcn](), focus="simulation",
                          search="lm", max_iter=30, key=0, progress=False,
                          n_starts=N_STARTS if fcn == "sig3" else 1)

    def score(m: nlid.NonlinearARX, d: nlid.IOData) -> float:
        return 1e3 * _rmse(d.y[20:, 0], emps_position(m, d)[20:])

    label = (f"velocity NLARX lin(v:{nv},F:{nf}){' + tanh(v/5mm/s)' if friction else ''}, "
             f"{fcn}, sim. focus on v, position = integral")
    return Candidate(label, fit, score)


def emps_position_candidate(friction: bool, fcn: str) -> Candidate:
    """An NLARX on the position itself, fitted on the simulated position (the scored signal).

    Regressors qm(t-1), qm(t-2), F(t-1) and optionally ``tanh((qm(t-1) - qm(t-2)) / (Ts 5 mm/s))``
    (the smooth sign of the velocity). Fitting the velocity's simulation error weighs every
    velocity error alike; the position's error weighs the slow ones that integrate into drift.
    """
    yn, un = "Position", "Motor force"
    regs: list[Any] = [nlid.LinearRegressor([yn, un], [[1, 2], [1]])]
    if friction:
        regs.append(nlid.CustomRegressor(
            [yn, yn], [[1], [2]], lambda a, b: jnp.tanh((a - b) / (TS_EMPS * 0.005)),
            name="tanh_v"))
    makers = {"linear": lambda: nlid.LinearFcn(), "sig3": lambda: nlid.SigmoidNetwork(3)}

    def fit(d: nlid.IOData) -> nlid.NonlinearARX:
        return nlid.nlarx(d, regs, makers[fcn](), focus="simulation", search="lm",
                          max_iter=40, key=0, progress=False,
                          n_starts=N_STARTS if fcn == "sig3" else 1)

    def score(m: nlid.NonlinearARX, d: nlid.IOData) -> float:
        return 1e3 * _rmse(d.y[20:, 0], sim_from_opening(m, d, 20)[20:])

    label = (f"position NLARX lin(q:2,F:1){' + tanh(v/5mm/s)' if friction else ''}, {fcn}, "
             "sim. focus on q")
    return Candidate(label, fit, score)


def emps_search_space() -> list[Candidate]:
    return ([emps_candidate(fr, f) for f in ("linear", "sig3") for fr in (False, True)]
            + [emps_position_candidate(fr, f) for f in ("linear", "sig3") for fr in (False, True)])


def emps_any_candidate(family: str, friction: bool, fcn: str) -> Candidate:
    maker = emps_position_candidate if family == "position" else emps_candidate
    return maker(friction, fcn)


EMPS_CHOSEN = {"cv": dict(family="position", friction=True, fcn="sig3"),
               "fpe": dict(family="position", friction=False, fcn="sig3")}


# --------------------------------------------------------------------------- driver
def fpe(rmse: float, n_params: int, N: int) -> float:
    """Akaike's final prediction error of the scored simulation on a whole record.

    ``V (1 + p/N) / (1 - p/N)`` with ``V = rmse²`` the mean squared error of the benchmark's own
    simulation (the same signal and unit for every candidate family: the EMPS velocity models
    are judged on the position they integrate to) and ``p`` the model's parameter count.
    """
    V, p = rmse ** 2, n_params
    return float(V * (1 + p / N) / (1 - p / N)) if p < N else np.inf


RULES = {"cv": "lowest mean 2-fold blocked CV hold-out RMSE in the training record",
         "fpe": "lowest FPE of the simulation on the whole training record"}


def evaluate(c: Candidate, train: nlid.IOData) -> tuple[list[float], Any, float, float]:
    """CV hold-out RMSEs, the model fitted on the whole record, its RMSE there and its FPE."""
    h = cross_validate(c, train)
    try:
        m = c.fit(train)
        tr = c.score(m, train)
    except (ValueError, FloatingPointError):
        return h, None, np.inf, np.inf
    return h, m, tr, fpe(tr, m.report.n_params, train.N)


def run(name: str, train: nlid.IOData, test: nlid.IOData, chosen: dict[str, Candidate],
        space: list[Candidate] | None, unit: str) -> list[dict]:
    """Score the chosen candidate of each rule (after the search, when ``space`` is given)."""
    done: dict[str, tuple[tuple[list[float], Any, float, float], float]] = {}
    if space is not None:
        print(f"\n{name}: candidate search (inside the training record; test unseen)")
        best: dict[str, tuple[float, Candidate]] = {}
        for c in space:
            t0 = time.perf_counter()
            ev = evaluate(c, train)
            h, f = ev[0], ev[3]
            done[c.label] = (ev, time.perf_counter() - t0)
            print(f"  {c.label:80s} hold-out {h[0]:7.3f} {h[1]:7.3f}  mean {np.mean(h):7.3f} "
                  f"{unit}  FPE {f:.4g}  {done[c.label][1]:5.0f} s", flush=True)
            for rule, v in (("cv", float(np.mean(h))), ("fpe", f)):
                if rule not in best or v < best[rule][0]:
                    best[rule] = (v, c)
        chosen = {rule: b[1] for rule, b in best.items()}
        for rule, c in chosen.items():
            print(f"  best by {rule}: {c.label}")
    rows = []
    for rule, c in chosen.items():
        if c.label not in done:  # the search already evaluated the candidates it chose
            t0 = time.perf_counter()
            done[c.label] = (evaluate(c, train), time.perf_counter() - t0)
        (h, m, tr, f), elapsed = done[c.label]
        if m is None:
            raise RuntimeError(f"{name}: the chosen candidate {c.label!r} failed to fit")
        te = c.score(m, test)
        rows.append(dict(benchmark=name, model=c.label, how=RULES[rule], train=tr,
                         holdout=float(np.mean(h)), holdout_folds=h, test=te,
                         time=elapsed, unit=unit, published=PUBLISHED[name]))
        print(f"{name}, by {rule}: {c.label}\n  train {tr:.3f} {unit}, hold-out (CV) "
              f"{np.mean(h):.3f} {unit} ({h[0]:.3f}, {h[1]:.3f}), FPE {f:.4g}, "
              f"test {te:.3f} {unit}, {elapsed:.0f} s", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| benchmark | model and settings | how chosen | train RMSE | training hold-out RMSE "
             "| test RMSE | time | published best |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        u = r["unit"]
        lines.append(f"| {r['benchmark']} | {r['model']} | {r['how']} | {r['train']:.3f} {u} | "
                     f"{r['holdout']:.3f} {u} | {r['test']:.3f} {u} | {r['time']:.0f} s | "
                     f"{r['published']} |")
    return "\n".join(lines)


def spread(train: nlid.IOData, test: nlid.IOData, n_keys: int) -> None:
    """Diagnostic, not a selection: train and test RMSE of the penalised tanks network for
    every λ of the grid and the keys 0 .. n_keys-1 (one start each)."""
    print("\ntanks: penalised SigmoidNetwork(10) on lin(2,2) + sqrt(y), one start per key")
    for lam in (0.0, *TANKS_LAMBDAS):
        for key in range(n_keys):
            c = tanks_candidate(2, 2, True, "sig10", lam, key, n_starts=1)
            try:
                m = c.fit(train)
                tr, te = c.score(m, train), c.score(m, test)
            except (ValueError, FloatingPointError):
                tr = te = np.inf
            print(f"  λ = {lam:<6g} key {key}: train {tr:.3f} V, test {te:.3f} V", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["tanks", "emps"], default=None)
    ap.add_argument("--search", action="store_true",
                    help="run the whole candidate search (CV in the training record) first")
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    ap.add_argument("--spread", type=int, default=0, metavar="K",
                    help="also print the tanks network's train/test RMSE for every λ and keys "
                    "0..K-1 (a diagnostic of the start's effect, not used to choose)")
    args = ap.parse_args()
    data = data_dir()
    if not data.is_dir():
        print(f"benchmark data folder {data} is absent (set NLID_SHARED_DATA); nothing to do")
        sys.exit(0)
    rows = []
    if args.only in (None, "tanks"):
        train, test = nlid.datasets.cascaded_tanks(data / "cascaded_tanks")
        chosen = {r: tanks_candidate(**kw) for r, kw in TANKS_CHOSEN.items()}
        rows += run("tanks", train, test, chosen,
                    tanks_search_space() if args.search else None, "V")
        if args.spread:
            spread(train, test, args.spread)
    if args.only in (None, "emps"):
        train, test = nlid.datasets.emps(data / "emps")
        chosen = {r: emps_any_candidate(**kw) for r, kw in EMPS_CHOSEN.items()}
        rows += run("emps", train, test, chosen,
                    emps_search_space() if args.search else None, "mm")
    text = table(rows)
    print("\n" + text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

"""The MathWorks robot-arm workflow on the real measured record, for all four model families.

The record is the estimation record of the MathWorks example ("Online State Estimation Using
Identified Models - Nonlinear Models"): one joint of an industrial robot in closed loop, motor
torque in, motor speed out, 0.5 ms, decimated 10x as the example does. The calls are the
example's, with nlid's defaults for everything the example leaves at the toolbox's defaults:

* nonlinear ARX: linear and cubic regressors at lags 1:2:8 of both channels,
  ``WaveletNetwork(3)``, ``focus="simulation"``, ``search="gna"``;
* Hammerstein-Wiener: orders (7, 7, 1), ``PiecewiseLinear(10)`` at both ends;
* neural state space: the record decimated 2x more and normalised, 7 output and 7 input lags as
  14 states plus the measured speed as 15th output, four 300-sample segments (20 overlap, the
  last for validation), 1,500 epochs at learning rate 0.02; its figure is the fit of state 1;
* grey box: ``nlid.models.robot_arm(est)`` estimated by ``nlgreyest(search="lm", max_iter=20)``,
  its simulation fit, and the one-step fit of its predictor form (regularised towards the
  output-error model with λ = 0.1);
* the linear bar the nonlinear models are measured against (family ``linear``, no MATLAB
  figure): ``oe(est, (8, 8, 1))`` and the same structure as a linear nonlinear ARX on the
  simulation error.

"Fit" is ``nlid.compare(est, model)``, which starts each simulation from the estimated initial
state as MATLAB's ``compare`` does. MATLAB's figures are those the MathWorks example prints for
the same record. "Half split" fits each model on the first half of the decimated record and
scores it on the second half, simulated from the estimated state at the start of that half (the
record's two halves mirror each other, +20 and −20 rad/s; its last third alone is one plateau
that no training part covers).

``--filters`` adds the example's filter set-up for every family: each model's
``state_space()`` (the grey box: its predictor form, Euler steps of Ts/100), EKF, UKF and a
1,000-particle filter, predicting every sample and correcting every 10th. The particle filter
runs twice: as the bootstrap filter (the default) and with ``proposal="linearized",
regularization="auto"``. Each is run with the
form's own noise and with the noise that ``nlid.tune_noise`` learns on the training part (the
10-step prediction error, ``correct_every=10``; the particle filter takes the UKF's), and its
10-step fit is printed beside the model's free-run simulation fit on the same part.

Usage::

    python benchmarks/real_robot_arm.py [--families narx,hw,nss,greybox,linear] [--no-split]
    python benchmarks/real_robot_arm.py --filters [--families ...]

The data are read from ``../shared/data/robot_arm_mathworks/`` (relative to the repository) or the
folder ``$NLID_SHARED_DATA`` points at; the script says so and stops when they are absent.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import nlid

MATLAB = {"narx": 78.18, "hw": 89.91, "nss": 65.19, "greybox": 85.52, "predictor": 90.87}
# The table's filter columns: the particle filter as the bootstrap filter and with the
# linearised proposal and the regularisation kernel (the options nlid's demo uses for the
# neural state space).
FILTER_COLUMNS = ("ekf", "ukf", "pf", "pf_lin")
LABEL = {"narx": "nonlinear ARX", "hw": "Hammerstein-Wiener [7 7 1]",
         "nss": "neural state space (state 1)", "greybox": "grey box, output error",
         "predictor": "grey box, predictor form (1 step)",
         "oe": "linear reference: oe (8, 8, 1)",
         "linarx": "linear reference: nlarx, lags 1:8, LinearFcn, simulation focus"}
LABEL["linear"] = LABEL["oe"]  # the filter table's row of the family "linear" is its OE model


def shared_data() -> Path | None:
    """The shared benchmark folder, or None when it is absent."""
    env = os.environ.get("NLID_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return path if path.is_dir() else None


def load_record(folder: Path) -> nlid.IOData:
    """The real estimation record, decimated 10x (Ts = 5 ms)."""
    d = nlid.IOData.from_csv(folder / "robot_arm_mathworks" / "estimation.csv",
                             ["angular_velocity_rad_s"], ["torque_Nm"], time="time_s",
                             output_names=["Angular Velocity"], input_names=["Torque"],
                             name="estimation data")
    return d.resample(1, 10)


def fit_narx(est: nlid.IOData) -> Any:
    names = ["Angular Velocity", "Torque"]
    regs = [nlid.LinearRegressor(names, range(1, 8, 2)),
            nlid.PolynomialRegressor(names, range(1, 8, 2), order=3)]
    return nlid.nlarx(est, regs, nlid.WaveletNetwork(3), focus="simulation", search="gna",
                      progress=False, name="nlarx1")


def fit_oe(est: nlid.IOData) -> Any:
    """The linear bar: OE(8,8,1)."""
    return nlid.oe(est, (8, 8, 1), name="oe")


def fit_linarx(est: nlid.IOData) -> Any:
    """OE(8,8,1)'s structure as a linear nonlinear ARX (lags 1..8 of both channels) estimated
    on the simulation error."""
    names = ["Angular Velocity", "Torque"]
    return nlid.nlarx(est, [nlid.LinearRegressor(names, range(1, 9))], nlid.LinearFcn(),
                      focus="simulation", progress=False, name="linarx")


def fit_hw(est: nlid.IOData) -> Any:
    return nlid.nlhw(est, (7, 7, 1), nlid.PiecewiseLinear(10), nlid.PiecewiseLinear(10),
                     progress=False, name="nlhw1")


def nss_data(est: nlid.IOData, norm: Any = None) -> tuple[nlid.IOData, nlid.IOData, Any]:
    """The example's lagged-state data: (training segments, whole record, normaliser)."""
    e2 = est.resample(1, 2)
    if norm is None:
        e2n, norm = e2.normalize()
    else:
        e2n = norm.apply(e2)
    xy = nlid.lagged_states(e2n, 7, 7)
    # Four 300-sample segments with 20 overlap on the whole record; fewer on a shorter one.
    segments, start, n_seg = [], 0, 300
    while len(segments) < 4 and start < xy.N - 20:
        segments.append(xy[start:min(start + n_seg, xy.N)])
        start += n_seg - 20
    return nlid.merge(*segments), xy, norm


def fit_nss(est: nlid.IOData, key: int = 5) -> tuple[Any, Any]:
    data, xy, norm = nss_data(est)
    nx = xy.ny - 1
    model = nlid.NeuralStateSpace(
        nx=nx, nu=1, ny=nx + 1, Ts=xy.Ts,
        state_network=nlid.MLP([nx], activation="sigmoid", weights_init="glorot"),
        output_network=nlid.MLP([1], activation="sigmoid", weights_init="ones"),
        key=key, state_names=xy.output_names[:nx], output_names=xy.output_names,
        input_names=xy.input_names, name="nss")
    m = nlid.nlssest(data, model, epochs=1500, learning_rate=0.02, batch_size=300,
                     validate_last_experiment=True, key=key, progress=False)
    return m, norm


def fit_greybox(est: nlid.IOData) -> tuple[Any, Any]:
    nlgr = nlid.nlgreyest(est, nlid.models.robot_arm(est), search="lm", max_iter=20,
                          progress=False)
    pm = nlid.nlgreyest(est, nlid.predictor_form(nlgr), search="lm", max_iter=20,
                        regularization=(0.1, "model"), progress=False)
    return nlgr, pm


def scores(family: str, est: nlid.IOData, val: nlid.IOData | None) -> list[dict[str, Any]]:
    """Fit on ``est`` (and on ``val`` when given) for one family, with time and budget."""
    t0 = time.perf_counter()
    if family == "narx":
        m = fit_narx(est)
        rows = [("narx", m, lambda d: nlid.compare(d, m).fits["nlarx1"][0, 0])]
    elif family == "hw":
        m = fit_hw(est)
        rows = [("hw", m, lambda d: nlid.compare(d, m).fits["nlhw1"][0, 0])]
    elif family == "nss":
        m, norm = fit_nss(est)

        def nss_fit(d: nlid.IOData) -> float:
            xy = nss_data(d, norm)[1]
            return float(nlid.compare(xy, m).fits["nss"][0, 0])

        rows = [("nss", m, nss_fit)]
    elif family == "linear":
        oe, arx = fit_oe(est), fit_linarx(est)
        rows = [("oe", oe, lambda d: nlid.compare(d, oe).fits["oe"][0, 0]),
                ("linarx", arx, lambda d: nlid.compare(d, arx).fits["linarx"][0, 0])]
    elif family == "greybox":
        nlgr, pm = fit_greybox(est)
        rows = [("greybox", nlgr,
                 lambda d: nlid.compare(d, nlgr).fits[nlgr.name or "model1"][0, 0]),
                ("predictor", pm,
                 lambda d: nlid.compare(d, pm, horizon=1).fits[pm.name or "model1"][0, 0])]
    else:
        raise SystemExit(f"unknown family {family!r}")
    elapsed = time.perf_counter() - t0
    out = []
    for key, model, score in rows:
        rep = getattr(model, "report", None)
        budget = (f"{rep.iterations} iterations" if rep is not None and rep.iterations
                  else "1,500 epochs" if key == "nss" else "")
        out.append({"key": key, "fit": float(score(est)), "time": elapsed, "budget": budget,
                    "val": None if val is None else float(score(val))})
    return out


def real_record() -> nlid.IOData:
    """The decimated real record, or a clear stop when the shared data are absent."""
    folder = shared_data()
    if folder is None:
        raise SystemExit("the shared benchmark data (../shared/data) are absent; set "
                         "NLID_SHARED_DATA to the folder that holds robot_arm_mathworks/")
    return load_record(folder)


def run(families: list[str], split: bool) -> list[dict[str, Any]]:
    """Every family's figures: full-record fit, half-split train / hold-out fits, time."""
    est = real_record()
    half = est.N // 2
    table = []
    for fam in families:
        full = scores(fam, est, None)
        parts: list[dict[str, Any]] = ([{}] * len(full) if not split
                                       else scores(fam, est[:half], est[half:]))
        for f, p in zip(full, parts, strict=True):
            table.append({**f, "train_half": p.get("fit"), "holdout_half": p.get("val")})
    return table


def filter_forms(family: str, est: nlid.IOData, val: nlid.IOData) -> dict[str, Any]:
    """A family's model fitted on ``est`` and its filter forms for ``est`` and ``val``."""
    if family in ("narx", "hw", "linear"):
        m = {"narx": fit_narx, "hw": fit_hw, "linear": fit_oe}[family](est)
        ss = m.state_space()
        return {"train": (ss, est), "test": (ss, val), "out": 0,
                "sim": float(nlid.compare(val, m).fits[m.name][0, 0])}
    if family == "nss":
        m, norm = fit_nss(est)
        xy, xyv = nss_data(est, norm)[1], nss_data(val, norm)[1]
        ss = m.state_space(data=xy)
        out = xy.ny - 1  # the measured speed, the 15th output
        return {"train": (ss, xy), "test": (ss, xyv), "out": out,
                "sim": float(nlid.compare(xyv, m).fits["nss"][0, out])}
    if family != "greybox":
        raise SystemExit(f"unknown family {family!r}")
    nlgr, pm = fit_greybox(est)

    def form(d: nlid.IOData) -> Any:
        # The example's filter transition (Euler steps of Ts/100; the gain held over a sample),
        # started at rest at the record's first speed; P0 is the model's state prior. The
        # torque ramps linearly between samples (the form's default for a band-limited model),
        # from the record's first sample.
        y0 = float(d.y[0, 0])
        return pm.state_space(method="euler", substeps=100, gain_sampling="euler",
                              x0=[0.0, 0.0, y0, y0, y0], u0=d.u[0])

    return {"train": (form(est), est), "test": (form(val), val), "out": 0,
            "sim": float(nlid.compare(val, nlgr).fits[nlgr.name or "model1"][0, 0])}


def filter_scores(family: str, est: nlid.IOData, val: nlid.IOData) -> dict[str, Any]:
    """10-step fits on ``val`` of the EKF / UKF / PF, the form's noise and the tuned noise."""
    import dataclasses

    import jax

    fm = filter_forms(family, est, val)
    (ss_tr, d_tr), (ss_te, d_te), out = fm["train"], fm["test"], fm["out"]
    row: dict[str, Any] = {"key": family, "sim": fm["sim"]}

    def fit(ss: Any, kind: str) -> float | str:
        opts: dict[str, Any] = {}
        if kind.startswith("pf"):
            opts = {"n_particles": 1000, "key": jax.random.PRNGKey(0)}
            if kind == "pf_lin":
                opts.update(proposal="linearized", regularization="auto")
            kind = "pf"
        try:
            res = nlid.run_filter(nlid.estimator(ss, kind, **opts), d_te, correct_every=10)
        except FloatingPointError as exc:  # FilterDivergedError, or every particle lost
            return f"diverged ({exc})"[:60]
        return float(res.fit_percent[out])

    t0 = time.perf_counter()
    tuned = {}
    for kind in ("ekf", "ukf"):
        t = nlid.tune_noise(ss_tr, d_tr, kind, "scalar", objective="prediction",
                            correct_every=10)
        tuned[kind] = dataclasses.replace(ss_te, Q=t.Q, R=t.R, S=t.S)
    # The particle filter takes the UKF's noise: its own search (tune_noise(kind="pf"), a
    # simplex on a fixed-key objective) fitted the training half better and the other half
    # worse on this record (nonlinear ARX 72.4 % against 79.2 % with the UKF's noise).
    tuned["pf"] = tuned["pf_lin"] = tuned["ukf"]
    row["tune_time"] = time.perf_counter() - t0
    for kind in FILTER_COLUMNS:
        t1 = time.perf_counter()
        row[kind] = (fit(ss_te, kind), fit(tuned[kind], kind))
        row[kind + "_time"] = time.perf_counter() - t1
    return row


def print_filter_table(rows: list[dict[str, Any]], where: str) -> None:
    def num(v: Any) -> str:
        return f"{v:.2f} %" if isinstance(v, float) else str(v)

    print(f"\n10-step fits on {where} (predict every sample, correct every 10th): "
          "the form's noise -> tuned noise")
    print("| model | simulation | EKF | UKF | PF, bootstrap | PF, linearised + kernel | "
          "tuning time | PF run time: bootstrap / linearised |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        cells = " | ".join(f"{num(r[k][0])} -> {num(r[k][1])}" for k in FILTER_COLUMNS)
        print(f"| {LABEL[r['key']]} | {num(r['sim'])} | {cells} | {r['tune_time']:.0f} s | "
              f"{r['pf_time']:.0f} s / {r['pf_lin_time']:.0f} s |")


def print_table(table: list[dict[str, Any]]) -> None:
    def num(v: float | None) -> str:
        return "" if v is None else f"{v:.2f} %"

    print("| model | MATLAB | nlid | nlid − MATLAB | half split: train / hold-out | time | "
          "budget |")
    print("|---|---|---|---|---|---|---|")
    for r in table:
        k = r["key"]
        matlab, diff = ((f"{MATLAB[k]:.2f} %", f"{r['fit'] - MATLAB[k]:+.2f}") if k in MATLAB
                        else ("", ""))
        print(f"| {LABEL[k]} | {matlab} | {r['fit']:.2f} % | "
              f"{diff} | {num(r['train_half'])} / "
              f"{num(r['holdout_half'])} | {r['time']:.1f} s | {r['budget']} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="narx,hw,nss,greybox,linear")
    ap.add_argument("--no-split", action="store_true", help="skip the half-split figures")
    ap.add_argument("--filters", action="store_true",
                    help="the filters' 10-step fits instead of the models' fits")
    args = ap.parse_args(argv)
    fams: list[str] = [f.strip() for f in args.families.split(",") if f.strip()]
    if args.filters:
        est = real_record()
        half = est.N // 2
        print_filter_table([filter_scores(f, est[:half], est[half:]) for f in fams],
                           "the second half (models and noise fitted on the first)")
        if not args.no_split:
            print_filter_table([filter_scores(f, est[half:], est[:half]) for f in fams],
                               "the first half (models and noise fitted on the second)")
        return
    print_table(run(fams, not args.no_split))


if __name__ == "__main__":
    main(sys.argv[1:])

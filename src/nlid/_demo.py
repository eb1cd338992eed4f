"""``nlid demo``: the MathWorks example's workflow on the embedded robot-arm data, as a report.

The steps follow MathWorks' "Online State Estimation Using Identified Models - Nonlinear Models"
example: decimate both records 10x, identify a
nonlinear ARX model (wavelet network, simulation focus), a Hammerstein-Wiener model [7 7 1], a
neural state-space model on lagged states (decimated 20x, normalised) and the robot-arm grey-box
model with its predictor form; turn each into a state-space form; run an EKF, a UKF and a particle
filter 10 steps ahead (predict every sample, correct every 10th) on the validation data; write one
HTML page with the figures and a summary table.
"""

from __future__ import annotations

import html
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_demo", "MODEL_KEYS"]

MODEL_KEYS = ("narx", "hw", "nss", "greybox")
FILTER_KINDS = ("ekf", "ukf", "pf")
# The particle filter's options per model family, where they differ from the bootstrap
# defaults. The neural state space's form measures its 14 lagged states: a correction then
# tells the filter about the 9 uncorrected samples before it, and 1,000 bootstrap particles
# collapse onto one (10-step fits of 32 % and 3 % on the halves of the robot-arm record
# against the UKF's 51 % and 63 %). The linearised proposal with the regularisation kernel
# reaches 49 % and 60 % (benchmarks/real_robot_arm.py --filters); on the other families the
# bootstrap filter is as good and faster.
PF_OPTIONS: dict[str, dict[str, Any]] = {"nss": {"proposal": "linearized",
                                                 "regularization": "auto"}}
# The UKF's options per model family. The grey box's first filter step starts from its state
# prior (speeds spread by ±18.5 rad/s) at rest, where the friction bends sharply within
# ±1 rad/s of zero speed. With the default α = 1e-3 the sigma points sit within 0.05 rad/s of
# the mean, so the transform extrapolates that local curvature over the whole prior: the
# first output's predicted mean is −33 rad/s with a std of 47 (Monte Carlo over the prior:
# −0.03 and 18.3), the first correction is all but refused and the first 50 samples are
# ~30 rad/s off (10-step fit 69.8 % against the EKF's 91.6 %). α = 1 spreads the sigma points
# over the prior (mean −0.05, std 18.2) and the UKF fits 91.6 % as well.
UKF_OPTIONS: dict[str, dict[str, Any]] = {"greybox": {"alpha": 1.0}}


def _table_html(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


@dataclass
class _Report:
    """Collects sections (text, tables, figures) and writes one HTML page plus PNG files."""

    out: Path
    sections: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        self.sections.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def pre(self, text: str) -> None:
        self.sections.append(f"<pre>{html.escape(text)}</pre>")

    def figure(self, fig: Any, name: str, caption: str) -> None:
        import matplotlib.pyplot as plt

        path = self.out / f"{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        self.figures.append(path.name)
        self.sections.append(
            f'<figure><img src="{path.name}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )

    def write(self, title: str) -> Path:
        page = (
            "<!DOCTYPE html><html><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>"
            "body{font-family:sans-serif;max-width:1050px;margin:2em auto;color:#222}"
            "img{max-width:100%}pre{background:#f5f5f5;padding:.8em;overflow-x:auto}"
            "table{border-collapse:collapse;margin:1em 0}"
            "td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}"
            "th{background:#eee}figcaption{color:#555;font-size:90%}"
            "</style></head><body>"
            f"<h1>{html.escape(title)}</h1>"
            + "\n".join(self.sections)
            + "</body></html>"
        )
        path = self.out / "index.html"
        path.write_text(page, encoding="utf-8")
        return path


@dataclass
class _ModelRun:
    """What one model family contributes to the report."""

    key: str
    label: str
    model: Any
    summary: str
    fit_est: float
    fit_val: float
    fit_val_10: float
    est_time: float
    filter_data: Any
    ss: Any
    # (form, data) the noise covariances are tuned on: the form of the same model structure
    # fitted on the first half of the estimation data, and the second half (see _held_out)
    tune_on: tuple[Any, Any] | None = None
    filter_fits: dict[str, float] = field(default_factory=dict)
    recipe_fits: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    filter_rates: dict[str, float] = field(default_factory=dict)
    filter_results: dict[str, Any] = field(default_factory=dict)
    output: int = 0  # which output channel the scopes show


# Short labels of the summary columns for the console (the report's table spells them out).
_CONSOLE_HEADER = (["model", "est. fit", "val. sim", "val. 10-step"]
                   + [f"{k.upper()} 10-step" for k in FILTER_KINDS] + ["est. time"]
                   + [f"{k.upper()} speed" for k in FILTER_KINDS])


def _console_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Aligned text lines: the header, a rule, then the rows (first column left-aligned)."""
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]

    def line(cells: Sequence[str]) -> str:
        return " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                          for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    return [line(header), "-+-".join("-" * w for w in widths), *(line(r) for r in rows)]


def _pct(v: float) -> str:
    """A fit for the table; a simulation that diverged has no fit."""
    return f"{v:.2f}" if np.isfinite(v) else "diverges"


def _narx(est: Any, val: Any, quick: bool, rep: _Report, progress: bool) -> _ModelRun:
    import nlid

    names = [est.output_names[0], est.input_names[0]]
    L = nlid.LinearRegressor(names, range(1, 8, 2))
    P = nlid.PolynomialRegressor(names, range(1, 8, 2), order=3)

    def fit(d: Any) -> Any:
        return nlid.nlarx(d, [L, P], nlid.WaveletNetwork(3), focus="simulation", search="gna",
                          max_iter=5 if quick else 20, name="nlarx1", progress=progress)

    t0 = time.perf_counter()
    m = fit(est)
    dt = time.perf_counter() - t0
    cmp10 = nlid.compare(val, m, horizon=10)
    cmp_sim = nlid.compare(val, m)
    rep.figure(cmp10.plot(), "narx_compare", "Nonlinear ARX: 10-step-ahead prediction of the "
               "validation data (compare(vData, nlarx1, 10))")
    return _ModelRun("narx", "Nonlinear ARX (wavelet network)", m, str(m),
                     float(m.report.fit_percent[0]), float(cmp_sim.fits["nlarx1"][0, 0]),
                     float(cmp10.fits["nlarx1"][0, 0]), dt, val, m.state_space(),
                     tune_on=_held_out(lambda a, b: fit(a).state_space(), est, quick))


def _hw(est: Any, val: Any, quick: bool, rep: _Report, progress: bool) -> _ModelRun:
    import matplotlib.pyplot as plt

    import nlid

    def fit(d: Any) -> Any:
        return nlid.nlhw(d, (7, 7, 1), nlid.PiecewiseLinear(10), nlid.PiecewiseLinear(10),
                         max_iter=5 if quick else 20, name="nlhw1", progress=progress)

    t0 = time.perf_counter()
    m = fit(est)
    dt = time.perf_counter() - t0
    cmp_sim = nlid.compare(val, m)
    rep.figure(cmp_sim.plot(), "hw_compare", "Hammerstein-Wiener: simulated response on the "
               "validation data (compare(vData, nlhw1))")
    # The state plot of the MathWorks example: the linear block driven by w = f_in(u) from zero
    # initial states.
    _, xs = m.simulate(val, return_states=True)
    x = xs[0]  # one state array per experiment
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(val.time, x, lw=0.9, label=list(m.state_names))
    ax.set_xlabel("Time (seconds)")
    ax.set_ylabel("States (X)")
    # One line per state of the linear block: name them (outside the axes: 14 entries).
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7,
              ncol=1 + (m.nx - 1) // 10, frameon=False)
    ax.set_title("Hammerstein-Wiener: linear-block states on the validation input")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    rep.figure(fig, "hw_states", "States of the linear block driven by w = f(u) "
               "(zero initial conditions)")
    fit_sim = float(cmp_sim.fits["nlhw1"][0, 0])
    return _ModelRun("hw", "Hammerstein-Wiener [7 7 1]", m, str(m),
                     float(m.report.fit_percent[0]), fit_sim, fit_sim, dt, val, m.state_space(),
                     tune_on=_held_out(lambda a, b: fit(a).state_space(), est, quick))


def _nss(est: Any, val: Any, quick: bool, rep: _Report, key: int,
         progress: bool) -> _ModelRun:
    import matplotlib.pyplot as plt

    import nlid

    # As the MathWorks example: decimate 2x more, normalise with the estimation statistics, 7 output
    # and 7 input lags as 14 states (plus the measured output as the 15th output), four 300-sample
    # segments with 20 samples overlap, the last one held out for validation.
    e2, v2 = est.resample(1, 2), val.resample(1, 2)
    e2n, norm = e2.normalize()
    v2n = norm.apply(v2)
    XY = nlid.lagged_states(e2n, 7, 7)
    XYv = nlid.lagged_states(v2n, 7, 7)
    nx, n_seg = XY.ny - 1, 300

    def fit(xy: Any) -> Any:
        # Segments of 300 samples overlapping by 20, at most four, the last held out.
        segments: list[Any] = []
        start = 0
        while len(segments) < 4 and start < xy.N - 20:
            segments.append(xy[start:min(start + n_seg, xy.N)])
            start += n_seg - 20
        model = nlid.NeuralStateSpace(
            nx=nx, nu=1, ny=nx + 1, Ts=xy.Ts,
            state_network=nlid.MLP([nx], activation="sigmoid", weights_init="glorot"),
            output_network=nlid.MLP([1], activation="sigmoid", weights_init="ones"),
            key=key, state_names=xy.output_names[:nx], output_names=xy.output_names,
            input_names=xy.input_names)
        # The example's 1,500 epochs take seconds here, so the quick run keeps them.
        return nlid.nlssest(nlid.merge(*segments), model, epochs=1500, learning_rate=0.02,
                            batch_size=n_seg, validate_last_experiment=True, key=key,
                            progress=progress)

    t0 = time.perf_counter()
    m = fit(XY)
    dt = time.perf_counter() - t0
    m.name = "nss"
    cmp_e = nlid.compare(XY, m)
    cmp_v = nlid.compare(XYv, m)
    fits_e = cmp_e.fits["nss"][0]
    out = XYv.ny - 1
    sim = cmp_v.outputs["nss"]
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(XYv.time, XYv.y[:, out], color="0.3", lw=1, label="measured (normalised)")
    ax.plot(XYv.time, sim.y[:, out], lw=1, label=f"model ({cmp_v.fits['nss'][0, out]:.2f}%)")
    ax.set_xlabel("Time (seconds)")
    ax.set_ylabel(XYv.output_names[out])
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title("Neural state space: simulated output on the validation data")
    fig.tight_layout()
    rep.figure(fig, "nss_compare", "Neural state space: simulated 15th output (the measured "
               "speed) on the normalised validation data")
    ss = m.state_space(data=XY)
    run = _ModelRun("nss", "Neural state space (14 lagged states)", m, str(m),
                    float(fits_e[out]), float(cmp_v.fits["nss"][0, out]),
                    float(cmp_v.fits["nss"][0, out]), dt, XYv, ss, output=out,
                    tune_on=_held_out(lambda a, b: fit(a).state_space(data=a), XY, quick))
    run.summary += "\nFits of the 14 states on the estimation data: " + ", ".join(
        f"{f:.1f}" for f in fits_e[:nx]) + " %"
    return run


def _greybox(est: Any, val: Any, quick: bool, rep: _Report, progress: bool) -> _ModelRun:
    import nlid

    iters = 5 if quick else 20

    def fit(d: Any) -> tuple[Any, Any]:
        nlgr = nlid.nlgreyest(d, nlid.models.robot_arm(d), search="lm", max_iter=iters,
                              progress=progress)
        pm = nlid.nlgreyest(d, nlid.predictor_form(nlgr), search="lm", max_iter=iters,
                            regularization=(0.1, "model"), estimate_covariance=False,
                            progress=progress)
        return nlgr, pm

    t0 = time.perf_counter()
    nlgr, pm = fit(est)
    nlgr.name = "Original model (no process noise)"
    pm.name = "Predictor form"
    dt = time.perf_counter() - t0
    cmp_e = nlid.compare(est, nlgr, pm, horizon=1)
    cmp_v = nlid.compare(val, nlgr, pm, horizon=1)
    rep.figure(cmp_e.plot(), "greybox_compare_est", "Grey box: the output-error model and the "
               "predictor form on the estimation data (compare(eData, nlgr, PredictorModel))")
    rep.figure(cmp_v.plot(), "greybox_compare_val", "Grey box: the same on the validation data")
    sim_v = nlid.compare(val, nlgr)
    run = _ModelRun("greybox", "Grey box, predictor form", pm, str(nlgr) + "\n\n" + str(pm),
                    float(pm.report.fit_percent[0]), float(sim_v.fits[nlgr.name][0, 0]),
                    float(cmp_v.fits[pm.name][0, 0]), dt, val, _greybox_form(pm, val),
                    tune_on=_held_out(lambda a, b: _greybox_form(fit(a)[1], b), est, quick))
    return run


def _greybox_form(pm: Any, d: Any) -> Any:
    """The grey-box predictor form's state-space form for the filters on record ``d``.

    The MathWorks example's filter transition: Euler steps of Ts/100. The predictor form's
    continuous-time noise K e becomes Ts² K Λ Kᵀ over one sample when e is held
    (gain_sampling="euler"); the continuous-time K Λ Kᵀ taken as a per-sample covariance
    overstates it by 1/Ts². A run starts at rest: deflections zero, the three speeds at the
    record's first measured speed (the model's own initial-state rule); P0 is the model's state
    prior (the spread of its states on the estimation data). The model holds the torque
    band-limited, so the form ramps it linearly between samples (its state carries the
    previous torque, the first one the record's own first sample).
    """
    y0 = float(d.y[0, 0])
    return pm.state_space(Ts=d.Ts, method="euler", substeps=100, gain_sampling="euler",
                          x0=np.array([0.0, 0.0, y0, y0, y0]), u0=d.u[0])


def _held_out(form_of: Callable[[Any, Any], Any], d: Any,
              quick: bool) -> tuple[Any, Any] | None:
    """What the noise is tuned on: ``form_of(first_half, second_half)``, the form of a model of
    the same structure fitted on ``d``'s first half for a run over the second half, and that
    second half (``None`` for the quick run).

    The filters predict records the model was not fitted on. Tuned on the model's own
    estimation data, where its errors are smallest, the noise came out too small for new data:
    on the demo's validation record the nonlinear ARX UKF fell from 85.1 % with the form's own
    noise to 74.2 % with noise tuned on the estimation record, and the Hammerstein-Wiener EKF
    from 83.1 % to 81.5 %; with noise tuned on held-out data that EKF fits 86.6 %.
    """
    if quick:
        return None
    n = d.N // 2
    return form_of(d[:n], d[n:]), d[n:]


def _tuned_forms(run: _ModelRun, quick: bool) -> dict[str, Any]:
    """Per filter kind, the validation form with its noise scaled as learned on held-out data.

    ``nlid.tune_noise`` minimises the 10-step prediction error of the filter that corrects every
    10th sample (the use below) over one factor on the form's ``Q`` and one on its ``R``, for
    the model fitted on the first half of the estimation data, on the second half. The factors
    then scale the full model's own ``Q``, ``R`` (and ``S`` by their geometric mean): the
    recipe's shape is kept, its level is the one the held-out errors call for. The particle
    filter takes the UKF's noise. The quick run keeps the forms' own noise.
    """
    import nlid

    if run.tune_on is None or quick:
        return {}
    ss_half, d_half = run.tune_on
    out: dict[str, Any] = {}
    for kind in ("ekf", "ukf"):
        opts = UKF_OPTIONS.get(run.key, {}) if kind == "ukf" else {}
        _, info = nlid.tune_noise(ss_half, d_half, kind, "scalar", objective="prediction",
                                  correct_every=10, return_info=True, **opts)
        out[kind] = _scaled_noise(run.ss, info.theta)
    out["pf"] = out["ukf"]
    return out


def _scaled_noise(ss: Any, theta: Any) -> Any:
    """``ss`` with its noise scaled by the log-factors of a ``"scalar"`` tuning.

    ``tune_noise``'s ``"scalar"`` structure scales the Cholesky factors by ``e^a`` and ``e^b``:
    ``Q = e^{2a} Q0``, ``R = e^{2b} R0``, ``S = e^{a+b} S0``.
    """
    import dataclasses

    a, b = (float(v) for v in theta)
    return dataclasses.replace(ss, Q=np.exp(2 * a) * ss.Q, R=np.exp(2 * b) * ss.R,
                               S=None if ss.S is None else np.exp(a + b) * ss.S)


def _filters(run: _ModelRun, quick: bool, rep: _Report, key: int) -> None:
    import matplotlib.pyplot as plt

    import nlid

    d = run.filter_data
    tuned = _tuned_forms(run, quick)
    fig, axes = plt.subplots(len(FILTER_KINDS), 1, figsize=(9, 7), sharex=True)
    for ax, kind in zip(axes, FILTER_KINDS, strict=True):
        opts: dict[str, Any] = dict(UKF_OPTIONS.get(run.key, {})) if kind == "ukf" else {}
        if kind == "pf":
            opts = {"n_particles": 200 if quick else 1000, "key": key,
                    **PF_OPTIONS.get(run.key, {})}
        run.recipe_fits[kind] = float("nan")
        res = filt = None
        forms = [("own", run.ss)] + ([("learned", tuned[kind])] if kind in tuned else [])
        for which, form in forms:
            f = nlid.estimator(form, kind, **opts)
            try:
                r = nlid.run_filter(f, d, correct_every=10)
            except FloatingPointError as exc:  # diverged, or every particle lost
                # Reported, not hidden: the table shows "diverges" and the note says where.
                run.notes.append(f"{kind.upper()} with the {which} noise: {exc}")
                continue
            if which == "own":
                run.recipe_fits[kind] = float(r.fit_percent[run.output])
            res, filt = r, f  # the learned noise's run, when it ran, is the one shown
        ax.plot(d.time, d.y[:, run.output], color="0.3", lw=1, label="measured")
        if res is None or filt is None:
            run.filter_fits[kind] = run.filter_rates[kind] = float("nan")
        else:
            # Throughput of the compiled filter: time a second, identical run.
            t0 = time.perf_counter()
            nlid.run_filter(filt, d, correct_every=10)
            elapsed = time.perf_counter() - t0
            run.filter_results[kind] = res
            run.filter_fits[kind] = float(res.fit_percent[run.output])
            run.filter_rates[kind] = d.N / elapsed
            ax.plot(d.time, res.outputs[:, run.output], lw=1,
                    label=f"{kind.upper()} 10-step prediction ({run.filter_fits[kind]:.2f}%)")
        ax.set_ylabel(d.output_names[run.output], fontsize=8)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("Time (seconds)")
    noise = "noise level learned on held-out data" if tuned else "the form's own noise"
    axes[0].set_title(f"{run.label}: 10-step-ahead estimation (correct every 10th sample, "
                      f"{noise})")
    fig.tight_layout()
    rep.figure(fig, f"{run.key}_scopes", f"{run.label}: measured output and the 10-step-ahead "
               "predictions of the EKF, UKF and particle filter")


def _split_user_data(d: Any, validation_fraction: float) -> tuple[Any, Any]:
    """Estimation and validation parts: two experiments as they are, else the record's end."""
    if d.n_experiments >= 2:
        return d.experiment(0), d.experiment(1)
    if not 0 < validation_fraction < 1:
        raise ValueError(f"'validation_fraction' must be in (0, 1); got {validation_fraction}")
    n_est = int(round(d.N * (1 - validation_fraction)))
    return d[:n_est], d[n_est:]


def run_demo(
    out: str | Path = "nlid-report",
    quick: bool = False,
    models: Sequence[str] = MODEL_KEYS,
    data: Any = None,
    validation_fraction: float = 0.3,
    key: int = 5,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> Path:
    """Run the demo workflow and write the report.

    Args:
        out: report folder (created if needed).
        quick: smaller training budgets (2 to 5 minutes on two cores, see
            docs/saving_and_cli.md).
        models: which model families to run: any of ``"narx"``, ``"hw"``, ``"nss"``,
            ``"greybox"`` (the grey box is the robot-arm model and needs the embedded data).
        data: optional IOData of the user's own (one input, one output) instead of the embedded
            set; used as given (no decimation). Two experiments are the estimation and
            validation records; a single record is split.
        validation_fraction: share of a single record kept for validation (its end).
        key: random seed of the network initialisation and the particle filter.
        log: where progress lines go.
        progress: show the estimators' progress bars (on a terminal; see ``progress`` of
            :func:`nlid.nlarx`).

    Returns:
        Path of the report's ``index.html``.
    """
    import matplotlib

    matplotlib.use("Agg")
    from . import datasets

    unknown = [m for m in models if m not in MODEL_KEYS]
    if unknown:
        raise ValueError(f"'models': unknown model(s) {unknown}; choose from {list(MODEL_KEYS)}")
    if data is not None and "greybox" in models:
        raise ValueError("'models': the grey-box model is the robot-arm model; it cannot run on "
                         "user data (leave it out of --models)")
    t_all = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = _Report(out)

    if data is None:
        log("Loading the embedded robot-arm data (2 kHz) and decimating 10x as the MathWorks "
            "example does...")
        est, val = datasets.robot_arm()
        est, val = est.resample(1, 10), val.resample(1, 10)
    else:
        est, val = _split_user_data(data, validation_fraction)
        if est.ny != 1 or est.nu != 1:
            raise ValueError("the demo workflow needs one input and one output; select them with "
                             "--inputs/--outputs")
    est.name, val.name = "estimation data", "validation data"
    log(str(est))
    log("")
    log(str(val))
    rep.heading("Data")
    if data is None:
        # Say what the numbers below are: a simulation, not a measurement of the arm.
        rep.pre("The embedded robot-arm records are SIMULATED, not measured: the three-mass "
                "flexible joint model\nwith its published parameters under a PI speed "
                "controller. They were made to resemble the\nmeasured record of the same arm: "
                "a stiff speed loop that needs torque up to 19 N*m (measured 25),\nand speed "
                "sensor noise coloured like the residual of a physical model on the measured "
                "record\n(2.1 rad/s rms; the true model fits the embedded records by 89 %). "
                "The fits below are therefore\nroughly what to expect on a real arm; the "
                "measured record's own figures are in docs/real_data.md\nand "
                "benchmarks/real_robot_arm.py.")
    rep.pre(f"{est}\n\n{val}")
    rep.figure(est.plot(val), "data", "Estimation and validation data")
    summary_at = len(rep.sections)

    runs: list[_ModelRun] = []
    steps = {"narx": lambda: _narx(est, val, quick, rep, progress),
             "hw": lambda: _hw(est, val, quick, rep, progress),
             "nss": lambda: _nss(est, val, quick, rep, key, progress),
             "greybox": lambda: _greybox(est, val, quick, rep, progress)}
    for k in MODEL_KEYS:
        if k not in models:
            continue
        log(f"\n=== {k}: identification ===")
        rep.heading({"narx": "Nonlinear ARX model", "hw": "Hammerstein-Wiener model",
                     "nss": "Neural state-space model", "greybox": "Nonlinear grey-box model"}[k])
        run = steps[k]()
        log(run.summary)
        rep.pre(run.summary)
        log(f"=== {k}: EKF, UKF and particle filter, 10 steps ahead ===")
        _filters(run, quick, rep, key)
        for kind in FILTER_KINDS:
            log(f"  {kind.upper()}: 10-step fit {_pct(run.filter_fits[kind])} % "
                f"({_pct(run.recipe_fits[kind])} % with the form's own noise), "
                f"{run.filter_rates[kind]:.0f} samples/s")
        for note in run.notes:
            log(f"  note: {note}")
            rep.pre(note)
        runs.append(run)

    header = (["model", "fit to estimation data %", "validation fit (simulation) %",
               "validation fit (10-step) %"]
              + [f"{k.upper()} 10-step fit % (form's own noise)" for k in FILTER_KINDS]
              + ["estimation time s"]
              + [f"{k.upper()} samples/s" for k in FILTER_KINDS])
    rows = [[r.label, _pct(r.fit_est), _pct(r.fit_val), _pct(r.fit_val_10)]
            + [f"{_pct(r.filter_fits[k])} ({_pct(r.recipe_fits[k])})" for k in FILTER_KINDS]
            + [f"{r.est_time:.1f}"]
            + [f"{r.filter_rates[k]:.0f}" if np.isfinite(r.filter_rates[k]) else "-"
               for k in FILTER_KINDS] for r in runs]
    elapsed = time.perf_counter() - t_all
    # The summary goes right after the data section, above the per-model details.
    noise_note = ("<p>The level of the filters' noise covariances Q and R is learned on data "
                  "the model was not fitted on: the same structure is fitted on the first half "
                  "of the estimation data, <code>nlid.tune_noise</code> finds one factor on "
                  "its form's Q and one on its R that minimise the 10-step prediction error "
                  "on the second half (a filter correcting every 10th sample), and the "
                  "factors scale the full model's own Q and R. The fits with each form's own "
                  "noise (its <code>state_space()</code> recipe) are in brackets.</p>"
                  if not quick else
                  "<p>Quick run: the filters use each form's own noise (its "
                  "<code>state_space()</code> recipe); the full run learns the noise level "
                  "on held-out estimation data with <code>nlid.tune_noise</code>.</p>")
    rep.sections[summary_at:summary_at] = ["<h2>Summary</h2>", _table_html(header, rows),
                                           noise_note,
                                           f"<pre>Total time: {elapsed:.1f} s</pre>"]
    log("\nSummary (fits in %, estimation time in s, filter speed in samples/s)")
    for line in _console_table(_CONSOLE_HEADER, rows):
        log("  " + line)
    path = rep.write("nlid demo: online state estimation with identified nonlinear models")
    log(f"\nReport written to {path} (total time {elapsed:.1f} s)")
    return path

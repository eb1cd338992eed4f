"""The ``nlid`` command line: ``demo``, ``fit``, ``sweep`` and ``filter``."""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

__all__ = ["main"]

_default_showwarning = warnings.showwarning


def _csv_list(text: str | None) -> list[str] | None:
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def _int_at_least(low: int, what: str) -> Callable[[str], int]:
    """An argparse type: an integer >= ``low``, with a plain message naming ``what`` otherwise."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}; got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"expected {what}; got {v}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_nonnegative_int = _int_at_least(0, "a non-negative integer")


def _parse_orders(text: str | None, model: str) -> tuple[int, int, int]:
    """``--orders``: three non-negative integers (``2,2,1`` by default)."""
    what = "na,nb,nk" if model == "arx" else "nb,nf,nk"
    fields = _csv_list(text) if text is not None else ["2", "2", "1"]
    try:
        orders = tuple(int(v) for v in fields or [])
    except ValueError:
        raise SystemExit(f"nlid: --orders needs three integers {what}; got {text!r}") from None
    if len(orders) != 3:
        raise SystemExit(f"nlid: --orders needs three integers {what}; got {text!r}")
    if min(orders) < 0:
        raise SystemExit(f"nlid: --orders must be non-negative integers {what}; got {text!r}")
    if orders[1] < 1:
        raise SystemExit(f"nlid: --orders: nb (the number of input coefficients) must be at "
                         f"least 1; got {text!r}")
    return orders[0], orders[1], orders[2]


def _ts_arg(text: str) -> float | str:
    """``--ts``: a number of seconds, or the name of the CSV column / MAT variable holding it."""
    try:
        return float(text)
    except ValueError:
        return text


_MODELS = ("arx", "oe", "narx", "hw")
_FOCUS = ("prediction", "simulation")
_SWEEP_HELP = ("Fit one model per point of a grid (a TOML or JSON file) as Dask tasks and print "
               "the table of fits. The grid file holds lists of values of the model options "
               "(orders, lags, units, focus, breakpoints, max_iter, model), swept as their "
               "Cartesian product, or 'points', a list of tables; options not in the grid take "
               "the values given here.")


def _add_data_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--inputs", help="input channels: comma-separated column or variable names")
    p.add_argument("--outputs", help="output channels: comma-separated column or variable names")
    p.add_argument("--ts", type=_ts_arg, default=None,
                   help="sample time: seconds, or the name of the CSV column or MAT variable "
                   "holding it (default for CSV files: the column 'Ts' if there is one; for "
                   "'nlid filter', else the model's sample time)")


def _add_model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, choices=list(_MODELS), help="model family")
    p.add_argument("--orders", default=None,
                   help="arx: na,nb,nk; oe and hw: nb,nf,nk (default 2,2,1)")
    p.add_argument("--lags", type=_positive_int, default=4,
                   help="narx: lags 1..LAGS of every output and input (default 4)")
    p.add_argument("--units", type=_positive_int, default=5,
                   help="narx: sigmoid-network units (default 5)")
    p.add_argument("--focus", choices=list(_FOCUS), default="simulation",
                   help="narx: estimation focus (default simulation)")
    p.add_argument("--breakpoints", type=_positive_int, default=10,
                   help="hw: break points of the piecewise-linear nonlinearities (default 10)")
    p.add_argument("--max-iter", type=_nonnegative_int, default=20,
                   help="search iterations (default 20)")
    p.add_argument("--experiment", type=_nonnegative_int, default=None,
                   help="use only this experiment of a multi-experiment file")


def _add_quiet_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("-q", "--quiet", action="store_true",
                   help=f"{what} (errors and warnings still show)")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nlid",
        description="Nonlinear system identification and online state estimation.",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")

    demo = sub.add_parser(
        "demo", help="run the robot-arm workflow on the embedded data and write a report",
        description="Run the workflow of the MathWorks robot-arm example (four model families, "
        "EKF/UKF/PF 10-step-ahead estimation) on the embedded robot-arm data, or on your own "
        "file, and write an HTML report with its figures.",
    )
    demo.add_argument("--out", default="nlid-report", help="report folder (default: %(default)s)")
    demo.add_argument("--quick", action="store_true",
                      help="smaller training budgets (2 to 5 minutes on two cores, depending "
                      "on what else runs)")
    demo.add_argument("--models", default="narx,hw,nss,greybox",
                      help="comma-separated model families (default: %(default)s)")
    demo.add_argument("--data", help="run on this CSV/MAT/NPZ file instead of the embedded data")
    _add_data_options(demo)
    demo.add_argument("--validation-fraction", type=float, default=0.3,
                      help="share of a single-record file kept for validation (default 0.3)")
    demo.add_argument("--key", type=int, default=5, help="random seed (default 5)")
    _add_quiet_option(demo, "no progress bars and no step-by-step log: only the report's "
                      "path is printed")

    fit = sub.add_parser("fit", help="identify a model from a data file and save it",
                         description="Identify a model from a CSV, MAT or NPZ file and save it "
                         "in the nlid format (load it in Python with nlid.load).")
    fit.add_argument("data", help="data file (.csv, .mat or .npz)")
    _add_data_options(fit)
    _add_model_options(fit)
    fit.add_argument("-o", "--output", required=True,
                     help="model file to write (.nlid); its folder must exist")
    _add_quiet_option(fit, "no progress bars and no model display: only the saved file's "
                      "path is printed")

    swp = sub.add_parser("sweep", help="fit one model per point of a grid file, in parallel",
                         description=_SWEEP_HELP)
    swp.add_argument("grid", help="grid file (.toml or .json)")
    swp.add_argument("data", help="estimation data file (.csv, .mat or .npz)")
    _add_data_options(swp)
    _add_model_options(swp)
    swp.add_argument("--validation", default=None,
                     help="validation data file (same channels): every model is simulated on it")
    where = swp.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int, default=None,
                       help="worker processes of the local cluster (default: one per point, at "
                       "most one per CPU core)")
    where.add_argument("--scheduler", default=None,
                       help="run on the Dask cluster of this scheduler address instead")
    where.add_argument("--serial", action="store_true",
                       help="run the points one after another in this process (no Dask)")
    swp.add_argument("--metric", default=None,
                     choices=["fit_percent", "validation_fit_percent", "mse", "fpe", "aic",
                              "bic"],
                     help="what 'best' means (default: the validation fit with --validation, "
                     "else aic)")
    swp.add_argument("-o", "--output", default=None,
                     help="write the best model to this file (.nlid); its folder must exist")

    flt = sub.add_parser("filter", help="run a saved model as an online state estimator",
                         description="Run an EKF, UKF or particle filter built from a saved "
                         "model over a data file, or online over lines read from standard input "
                         "(DATA = '-': one sample per line, inputs then outputs, comma "
                         "separated; an empty output field is a missing measurement). Writes "
                         "one CSV line per sample: time, the predicted outputs, the states.")
    flt.add_argument("model", help="model file (.nlid) written by 'nlid fit' or m.save()")
    flt.add_argument("data", help="data file, or '-' to read samples from standard input")
    _add_data_options(flt)
    flt.add_argument("--kind", choices=["ekf", "ukf", "pf"], default="ekf",
                     help="extended or unscented Kalman filter, or particle filter "
                     "(default: %(default)s)")
    flt.add_argument("--correct-every", type=_positive_int, default=1,
                     help="correct with every M-th measurement (default 1)")
    flt.add_argument("--particles", type=_positive_int, default=1000,
                     help="particle count for pf (default: %(default)s)")
    flt.add_argument("--missing", choices=["skip", "error"], default="skip",
                     help="a missing or non-finite field on standard input: 'skip' treats an "
                     "output as a missing measurement (the filter predicts through it) and holds "
                     "the previous input, with a note naming the line; 'error' stops "
                     "(default: %(default)s)")
    flt.add_argument("--key", type=int, default=0, help="random seed for pf")
    flt.add_argument("--proposal", choices=["bootstrap", "linearized"], default="bootstrap",
                     help="pf: 'linearized' moves the particles to each measurement (the "
                     "linearised optimal proposal, for many precise outputs) "
                     "(default: %(default)s)")
    flt.add_argument("--regularization", default=None, metavar="auto|H",
                     help="pf: after each resampling, a Gaussian kernel of bandwidth H in (0, 1) "
                     "shaped like the particles' covariance ('auto': Silverman's rule)")
    flt.add_argument("-o", "--output", default="-", help="CSV output file (default: stdout)")
    flt.add_argument("--allow-functions", action="store_true",
                     help="allow the model file to import the user functions it names")
    _add_quiet_option(flt, "no closing line with the fit or the speed")
    return parser


def _csv_header(p: Path) -> list[str]:
    import csv

    with p.open(newline="", encoding="utf-8-sig") as fh:
        return [c.strip() for c in next(csv.reader(fh), [])]


def _read_data(path: str, inputs: list[str] | None, outputs: list[str] | None,
               ts: float | str | None, default_ts: float | None = None) -> Any:
    import nlid

    p = Path(path)
    suffix = p.suffix.lower()
    if not p.is_file():
        raise SystemExit(f"nlid: no such data file {path!r}")
    try:
        if suffix == ".npz":
            d = nlid.IOData.from_npz(p)
            return d.select(outputs=outputs, inputs=inputs) if (outputs or inputs) else d
        if not inputs or not outputs:
            raise SystemExit("nlid: --inputs and --outputs are required for CSV and MAT files")
        if ts is None and suffix == ".csv":
            if "Ts" in _csv_header(p):
                ts = "Ts"
            elif default_ts is not None:
                ts = default_ts
                print(f"nlid: the CSV file has no 'Ts' column: using the model's sample time "
                      f"{default_ts:g} s", file=sys.stderr)
            else:
                raise SystemExit("nlid: the CSV file has no 'Ts' column: give the sample time "
                                 "with --ts SECONDS (or --ts COLUMN)")
        kw: dict[str, Any] = {} if ts is None else {"Ts": ts}
        if ts is None and suffix == ".mat" and default_ts is not None:
            kw = {"Ts": default_ts}
        if suffix == ".csv":
            return nlid.IOData.from_csv(p, outputs=outputs, inputs=inputs, **kw)
        if suffix == ".mat":
            return nlid.IOData.from_mat(p, y=outputs, u=inputs, **kw)
    except (ValueError, TypeError, KeyError, OSError) as err:  # bad names, Ts, file contents
        raise SystemExit(f"nlid: cannot read {path!r}: {err}") from None
    raise SystemExit(f"nlid: unsupported data file type {suffix!r} (use .csv, .mat or .npz)")


def _experiment_data(args: argparse.Namespace, path: str) -> Any:
    """The data file with the channel options, reduced to ``--experiment`` if given."""
    d = _read_data(path, _csv_list(args.inputs), _csv_list(args.outputs), args.ts)
    if args.experiment is not None:
        if args.experiment >= d.n_experiments:
            raise SystemExit(f"nlid: --experiment {args.experiment}: the file holds "
                             f"{d.n_experiments} experiment(s) (0 to {d.n_experiments - 1})")
        d = d.experiment(args.experiment)
    return d


def _fit_model(d: Any, *, model: str, orders: tuple[int, int, int], lags: int, units: int,
               focus: str, breakpoints: int, max_iter: int, progress: bool = True) -> Any:
    """The model of ``nlid fit`` (and of every ``nlid sweep`` point) from its options."""
    import nlid

    if model == "arx":
        return nlid.arx(d, orders)
    if model == "oe":
        return nlid.oe(d, orders, max_iter=max_iter, progress=progress)
    if model == "hw":
        return nlid.nlhw(d, orders, nlid.PiecewiseLinear(breakpoints),
                         nlid.PiecewiseLinear(breakpoints), max_iter=max_iter,
                         progress=progress)
    reg = nlid.LinearRegressor(d.output_names + d.input_names, range(1, lags + 1))
    return nlid.nlarx(d, [reg], nlid.SigmoidNetwork(units), focus=focus, max_iter=max_iter,
                      progress=progress)


def _cmd_fit(args: argparse.Namespace) -> int:
    orders = _parse_orders(args.orders, args.model)
    out = Path(args.output)
    if not out.parent.is_dir():  # checked before the fit, so that a long fit is never lost
        raise SystemExit(f"nlid: cannot write {args.output!r}: the folder {str(out.parent)!r} "
                         "does not exist")
    if out.is_dir():
        raise SystemExit(f"nlid: cannot write {args.output!r}: it is a folder")
    d = _experiment_data(args, args.data)
    n_min = min(d.N) if isinstance(d.N, list) else d.N
    if n_min < 2 * (sum(orders) + 1):
        raise SystemExit(f"nlid: the data hold {n_min} sample(s), too few to fit a model of "
                         f"orders {','.join(map(str, orders))}")
    t0 = time.perf_counter()
    m = _fit_model(d, model=args.model, orders=orders, lags=args.lags, units=args.units,
                   focus=args.focus, breakpoints=args.breakpoints, max_iter=args.max_iter,
                   progress=not args.quiet)
    if not args.quiet:
        print(m)
        print()
    try:
        m.save(args.output)
    except OSError as err:
        raise SystemExit(f"nlid: cannot write {args.output!r}: {err}") from None
    print(f"Saved to {args.output} ({time.perf_counter() - t0:.1f} s)")
    return 0


def _parse_line(line: str, lineno: int, nu: int, ny: int, missing: str,
                u_prev: Any) -> tuple[Any, Any]:
    """Inputs and outputs of one line of standard input (NaN outputs: missing measurements)."""
    import numpy as np

    fields = [f.strip() for f in line.split(",")]
    if len(fields) != nu + ny:
        raise SystemExit(f"nlid: line {lineno} has {len(fields)} fields; expected {nu} "
                         f"input(s) then {ny} output(s)")
    vals = np.empty(nu + ny)
    for j, f in enumerate(fields):
        what = f"input {j + 1}" if j < nu else f"output {j - nu + 1}"
        try:
            vals[j] = float(f) if f else np.nan
        except ValueError:
            raise SystemExit(f"nlid: line {lineno} of standard input: {what} is {f!r}, not a "
                             "number") from None
        if not np.isfinite(vals[j]):
            shown = repr(f) if f else "empty"
            if missing == "error":
                raise SystemExit(f"nlid: line {lineno} of standard input: {what} is {shown} "
                                 "(--missing error); give a number, or --missing skip to treat "
                                 "it as missing")
            if j < nu:
                if u_prev is None:
                    raise SystemExit(f"nlid: line {lineno} of standard input: {what} is "
                                     f"{shown} and there is no earlier input to hold")
                vals[j] = u_prev[j]
                print(f"nlid: line {lineno}: {what} is {shown}: holding the previous value",
                      file=sys.stderr)
            elif f and f.lower() != "nan":
                print(f"nlid: line {lineno}: {what} is {shown}: treated as a missing "
                      "measurement", file=sys.stderr)
    return vals[:nu], vals[nu:]


def _stream(filt: Any, ss: Any, lines: TextIO, out: TextIO, correct_every: int,
            missing: str = "skip") -> int:
    """Online use: one sample per line, estimates written (and flushed) as they arrive."""
    import jax
    import numpy as np

    nu, ny = ss.nu, ss.ny
    h = jax.jit(ss.h)  # the predicted output h(x(k|k-1), u(k)) before the correction
    k = 0
    u_prev = None
    for lineno, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        u, y = _parse_line(line, lineno, nu, ny, missing, u_prev)
        u_prev = u
        yhat = np.asarray(h(np.asarray(filt.state), u))
        if k % correct_every == 0 and np.all(np.isfinite(y)):
            filt.correct(y, u)
        x = np.asarray(filt.state)
        if not np.all(np.isfinite(x)):
            raise SystemExit(f"nlid: the filter's estimate became non-finite at line {lineno} "
                             "of standard input")
        row = [f"{k * ss.Ts:.10g}"] + [f"{v:.10g}" for v in yhat]
        out.write(",".join(row + [f"{v:.10g}" for v in x]) + "\n")
        out.flush()
        filt.predict(u)
        k += 1
    return k


def _check_channels(args: argparse.Namespace, ss: Any) -> None:
    """The --inputs/--outputs counts against the model's, before reading the data."""
    for opt, names, n in (("--inputs", _csv_list(args.inputs), ss.nu),
                          ("--outputs", _csv_list(args.outputs), ss.ny)):
        if names is not None and len(names) != n:
            kind = opt[2:-1]
            raise SystemExit(f"nlid: the model has {n} {kind}(s) but {opt} names {len(names)}: "
                             f"{','.join(names) or '(none)'}")


def _cmd_filter(args: argparse.Namespace) -> int:
    import numpy as np

    import nlid

    try:
        model = nlid.load(args.model, allow_functions=args.allow_functions)
    except (FileNotFoundError, ValueError, PermissionError, ImportError, TypeError) as err:
        raise SystemExit(f"nlid: cannot load the model: {err}") from None
    ss = model if isinstance(model, nlid.StateSpaceForm) else model.state_space()
    _check_channels(args, ss)
    opts: dict[str, Any] = {}
    if args.kind == "pf":
        reg: str | float | None = args.regularization
        if reg is not None and reg != "auto":
            try:
                reg = float(reg)
            except ValueError:
                raise SystemExit(f"nlid: error: --regularization must be 'auto' or a number in "
                                 f"(0, 1); got {reg!r}") from None
        opts = {"n_particles": args.particles, "key": args.key, "proposal": args.proposal,
                "regularization": reg}
    filt = nlid.estimator(ss, args.kind, **opts)
    d = None
    if args.data != "-":
        d = _read_data(args.data, _csv_list(args.inputs), _csv_list(args.outputs), args.ts,
                       default_ts=float(ss.Ts))
        if not np.isclose(d.Ts, ss.Ts, rtol=1e-9, atol=0):
            raise SystemExit(f"nlid: the data's sample time is {d.Ts:g} s but the model's is "
                             f"{ss.Ts:g} s: resample the data, or give the right --ts")
    try:
        out = sys.stdout if args.output == "-" else open(args.output, "w", encoding="utf-8")
    except OSError as err:
        raise SystemExit(f"nlid: cannot write {args.output!r}: {err}") from None
    try:
        names = list(ss.output_names or [f"y{i + 1}" for i in range(ss.ny)])
        states = list(ss.state_names or [f"x{i + 1}" for i in range(ss.nx)])
        header = ",".join(["time"] + [f"{n} (predicted)" for n in names] + states) + "\n"
        if d is None:
            out.write(header)
            t0 = time.perf_counter()
            n = _stream(filt, ss, sys.stdin, out, args.correct_every, args.missing)
            rate = n / max(time.perf_counter() - t0, 1e-9)
            if not args.quiet:
                print(f"nlid: {n} samples, {rate:.0f} samples/s", file=sys.stderr)
            return 0
        # The columns were chosen by --inputs/--outputs in the model's order: names may differ.
        res = nlid.run_filter(filt, d, correct_every=args.correct_every, check_names=False)
        res = res[0] if isinstance(res, list) else res
        out.write(header)  # only once the data were read: no partial file on a bad input
        for k in range(res.states.shape[0]):
            row = [f"{res.time[k]:.10g}"] + [f"{v:.10g}" for v in res.outputs[k]]
            out.write(",".join(row + [f"{v:.10g}" for v in res.states[k]]) + "\n")
        fit = np.round(res.fit_percent, 2).tolist() if res.fit_percent is not None else None
        if not args.quiet:
            print(f"nlid: fit of the {args.correct_every}-step-ahead predicted outputs: {fit} %",
                  file=sys.stderr)
        return 0
    finally:
        if out is not sys.stdout:
            out.close()


def _read_grid(path: str) -> Any:
    """The grid of a TOML or JSON file: a table of lists, or ``points`` (a list of tables)."""
    import json
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise SystemExit(f"nlid: no such grid file {path!r}")
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            with p.open("rb") as fh:
                grid: Any = tomllib.load(fh)
        elif suffix == ".json":
            grid = json.loads(p.read_text(encoding="utf-8"))
        else:
            raise SystemExit(f"nlid: unsupported grid file type {suffix!r} (use .toml or .json)")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SystemExit(f"nlid: cannot read the grid file {path!r}: {err}") from None
    if isinstance(grid, dict) and list(grid) == ["points"]:
        grid = grid["points"]
    return grid


def _sweep_points(args: argparse.Namespace, grid: Any) -> list[dict[str, Any]]:
    """The grid points as keyword arguments of ``_fit_model``, each option checked here."""
    from .scale._grid import grid_points

    checks: dict[str, Any] = {"lags": _positive_int, "units": _positive_int,
                              "breakpoints": _positive_int, "max_iter": _nonnegative_int}
    points = []
    for i, p in enumerate(grid_points(grid)):
        unknown = sorted(set(p) - {"model", "orders", "focus", *checks})
        if unknown:
            raise SystemExit(f"nlid: grid point {i} {p!r}: unknown key(s) {unknown}; a grid "
                             f"point may set: model, orders, lags, units, focus, breakpoints, "
                             "max_iter")
        q = dict(p)
        for key, choices in (("model", _MODELS), ("focus", _FOCUS)):
            if key in q and q[key] not in choices:
                raise SystemExit(f"nlid: grid point {i}: {key} must be one of "
                                 f"{', '.join(choices)}; got {q[key]!r}")
        for key, check in checks.items():
            if key in q:
                try:
                    q[key] = check(str(q[key]) if isinstance(q[key], int)
                                   and not isinstance(q[key], bool) else repr(q[key]))
                except argparse.ArgumentTypeError as err:
                    raise SystemExit(f"nlid: grid point {i}: {key}: {err}") from None
        model = q.get("model", args.model)
        if "orders" in q:
            v = q["orders"]
            text = ",".join(map(str, v)) if isinstance(v, list) else str(v)
            try:
                q["orders"] = _parse_orders(text, model)
            except SystemExit as err:
                raise SystemExit(f"nlid: grid point {i}: {str(err).removeprefix('nlid: ')}") \
                    from None
        points.append(q)
    return points


def _cmd_sweep(args: argparse.Namespace) -> int:
    import functools

    import nlid

    points = _sweep_points(args, _read_grid(args.grid))
    out = Path(args.output) if args.output else None
    if out is not None and (not out.parent.is_dir() or out.is_dir()):
        raise SystemExit(f"nlid: cannot write {args.output!r}: "
                         + ("it is a folder" if out.is_dir()
                            else f"the folder {str(out.parent)!r} does not exist"))
    d = _experiment_data(args, args.data)
    val = _experiment_data(args, args.validation) if args.validation else None
    fit = functools.partial(_fit_model, model=args.model,
                            orders=_parse_orders(args.orders, args.model), lags=args.lags,
                            units=args.units, focus=args.focus, breakpoints=args.breakpoints,
                            max_iter=args.max_iter, progress=False)
    client: Any = "serial" if args.serial else None
    try:
        if args.scheduler:
            from distributed import Client

            client = Client(args.scheduler)
        try:
            res = nlid.sweep(fit, points, data=d, validation=val, client=client,
                             n_workers=args.workers)
        finally:
            if args.scheduler:
                client.close()
    except ImportError as err:  # dask is an optional dependency
        raise SystemExit(f"nlid: {err}") from None
    print(res)
    if not any(r.ok for r in res):
        raise SystemExit(f"nlid: every grid point failed; point 0: {res[0].error}")
    if out is not None:
        best = res.best(args.metric)
        res.models[best.index].save(out)
        print(f"\nBest point {best.index} {best.point} saved to {args.output}")
    return 0


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--orders -1,2,1`` as ``--orders=-1,2,1``, so that our message (not argparse's) answers."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in ("--orders", "--lags", "--units", "--breakpoints", "--max-iter", "--particles",
                 "--correct-every", "--experiment", "--ts") and i + 1 < len(argv) \
                and argv[i + 1][:1] == "-" and argv[i + 1][1:2].isdigit():
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nlid`` console script.

    User errors (bad options, unreadable files, data that do not fit the model, a failed
    estimation) end with a one-line ``nlid: ...`` message, never a traceback; Ctrl-C prints
    ``nlid: interrupted`` and returns 130.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        The process exit code.

    Raises:
        SystemExit: with the message of a user error (argparse's exit code 2 for bad options).
    """
    parser = _build_parser()
    args = parser.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return _dispatch(parser, args)
    except KeyboardInterrupt:
        print("nlid: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, KeyError, IndexError, ArithmeticError, OSError) as err:
        # Anything the library refuses (its messages name the problem) ends as one line;
        # numpy.linalg.LinAlgError is a ValueError.
        import nlid

        if isinstance(err, nlid.EstimationError):
            raise SystemExit(f"nlid: estimation failed: {err}") from None
        raise SystemExit(f"nlid: error: {err}") from None


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    """An estimation warning as one ``nlid: warning: ...`` line (no source line); others as usual.
    """
    import nlid

    if issubclass(category, nlid.EstimationWarning):
        print(f"nlid: warning: {message}", file=sys.stderr if file is None else file)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


def _silent(_line: str) -> None:
    """The demo's log under ``--quiet``."""


def _dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.version:
        from . import __version__

        print(f"nlid {__version__}")
        return 0
    if args.command == "demo":
        from ._demo import run_demo

        data = None
        if args.data is not None:
            data = _read_data(args.data, _csv_list(args.inputs), _csv_list(args.outputs),
                              args.ts)
        path = run_demo(out=args.out, quick=args.quick, models=_csv_list(args.models) or [],
                        data=data, validation_fraction=args.validation_fraction, key=args.key,
                        log=_silent if args.quiet else print, progress=not args.quiet)
        if args.quiet:
            print(path)
        return 0
    if args.command == "fit":
        return _cmd_fit(args)
    if args.command == "filter":
        return _cmd_filter(args)
    if args.command == "sweep":
        return _cmd_sweep(args)
    parser.print_help()
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""A structure sweep on the cascaded tanks with ``nlid.sweep``: wall time on 1 and 2 workers.

26 grid points on the cascaded-tanks benchmark (data folder as in ``real_benchmarks.py``):

* NLARX: output lags na and input lags nb in 1..3, a 3-unit sigmoid or wavelet network (18);
* NLHW: orders (nb, nf, nk) in (1,1,1), (2,2,1), (2,3,1), (3,3,1), with a cubic polynomial or a
  4-break-point piecewise-linear input nonlinearity and a cubic output polynomial (8).

Every point is fitted on the first 75 % of the training record and scored by its simulation fit
on the last 25 % (``validation=``, initial state estimated): the test record is never seen by the
selection. The sweep runs once on a LocalCluster of 1 worker and once on 2 (cluster start
included in the wall time); the two runs must agree point by point. Before each run a control
(a pure-Python loop in 1 process, then in as many processes as workers) measures how much
parallelism the machine has left, since other jobs take cores away. The best point by validation
fit is scored on the test record as the benchmark prescribes (free run from the state estimated
on the first 50 samples, RMSE after them), as fitted and re-estimated on the whole training
record.

Usage (from the project root)::

    python benchmarks/sweep.py [--workers 1 2] [--points 8]
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import nlid

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_benchmarks import PUBLISHED, _rmse, data_dir, sim_from_opening  # noqa: E402

Y, U = "Tank 2 level", "Pump voltage"


def fit_tanks(d: nlid.IOData, family: str, na: int = 2, nb: int = 2, fcn: str = "sig3",
              orders: tuple[int, int, int] = (2, 2, 1), f_in: str = "poly3") -> Any:
    """One grid point: an NLARX (na, nb, fcn) or an NLHW (orders, f_in) model."""
    if family == "narx":
        reg = nlid.LinearRegressor([Y, U], [list(range(1, na + 1)), list(range(1, nb + 1))])
        net = nlid.WaveletNetwork(3) if fcn == "wav3" else nlid.SigmoidNetwork(3)
        # the level sensor reads 0 ... 10 V: prior knowledge of the sensor, not fitted
        return nlid.nlarx(d, [reg], net, focus="simulation", search="lm", max_iter=50, key=0,
                          output_limits=(0.0, 10.0), progress=False)
    fin = nlid.PiecewiseLinear(4) if f_in == "pwl4" else nlid.Polynomial1D(3)
    return nlid.nlhw(d, tuple(orders), fin, nlid.Polynomial1D(3), max_iter=50,
                     initial_state="estimate", estimate_process_noise=False, progress=False)


def grid() -> list[dict[str, Any]]:
    pts: list[dict[str, Any]] = [{"family": "narx", "na": na, "nb": nb, "fcn": f}
                                 for na in (1, 2, 3) for nb in (1, 2, 3) for f in ("sig3", "wav3")]
    pts += [{"family": "hw", "orders": o, "f_in": f}
            for o in ((1, 1, 1), (2, 2, 1), (2, 3, 1), (3, 3, 1)) for f in ("poly3", "pwl4")]
    return pts


def label(p: dict[str, Any]) -> str:
    if p["family"] == "narx":
        return f"NLARX lin({p['na']},{p['nb']}) {p['fcn']}"
    return f"NLHW {tuple(p['orders'])} {p['f_in']}/poly3"


def test_rmse(m: Any, test: nlid.IOData) -> float:
    return _rmse(test.y[50:, 0], sim_from_opening(m, test, 50)[50:])


_SPIN = "import time\nt = time.perf_counter()\ns = 0\nfor i in range(20_000_000):\n    s += i\n" \
        "print(time.perf_counter() - t)"


def control_speedup(n: int) -> float:
    """The speed-up ``n`` processes get right now: a pure-Python loop in 1, then in n at once.

    Other jobs on the machine take cores away; this control says how much parallelism was left
    for the sweep, independently of nlid and Dask.
    """
    def spin(k: int) -> list[float]:
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN], stdout=subprocess.PIPE,
                                  text=True) for _ in range(k)]
        return [float(p.communicate()[0]) for p in procs]

    one = spin(1)[0]
    return n * one / max(spin(n))


def same(a: nlid.SweepResult, b: nlid.SweepResult) -> bool:
    def eq(x: float, y: float) -> bool:
        return x == y or (math.isnan(x) and math.isnan(y))

    return all(ra.error == rb.error and eq(ra.validation_fit_percent, rb.validation_fit_percent)
               and eq(ra.aic, rb.aic) for ra, rb in zip(a, b, strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--points", type=int, default=None,
                    help="only every k-th point, k chosen to keep about this many (a quick check)")
    args = ap.parse_args()
    folder = data_dir()
    if not folder.is_dir():
        print(f"benchmark data folder {folder} is absent (set NLID_SHARED_DATA); nothing to do")
        sys.exit(0)
    train, test = nlid.datasets.cascaded_tanks(folder / "cascaded_tanks")
    n = int(0.75 * train.N)
    est, val = train[:n], train[n:]
    points = grid()
    if args.points is not None:
        points = points[:: max(1, len(points) // args.points)]
    runs: dict[int, nlid.SweepResult] = {}
    load: dict[int, float] = {}
    control: dict[int, float] = {}
    for w in args.workers:
        before = os.getloadavg()[0]
        control[w] = control_speedup(w)
        runs[w] = nlid.sweep(fit_tanks, points, data=est, validation=val, n_workers=w)
        # Other processes on the machine slow the workers down: the load shows how much.
        load[w] = max(before, os.getloadavg()[0])
        print(f"{w} worker(s): {runs[w].wall_s:.1f} s (load average {load[w]:.1f})", flush=True)
    first = runs[args.workers[0]]
    print("\n" + str(first))
    agree = all(same(first, r) for r in runs.values())
    best = first.best("validation_fit_percent")
    m = first.models[best.index]
    refit = fit_tanks(train, **best.point)
    print(f"\ncascaded tanks, {len(points)}-point NLARX/NLHW sweep (fit on the first 75 % of the "
          "training record, chosen by simulation fit on the last 25 %)\n")
    print(f"| workers | wall time | sum of fit times | speed-up | control speed-up | load average "
          f"({os.cpu_count()} cores) |")
    print("|---|---|---|---|---|---|")
    base = runs[args.workers[0]].wall_s
    for w, r in runs.items():
        fits = sum(x.time_s for x in r if not math.isnan(x.time_s))
        print(f"| {w} | {r.wall_s:.1f} s | {fits:.1f} s | {base / r.wall_s:.2f}x | "
              f"{control[w]:.2f}x | {load[w]:.1f} |")
    print("(control: what a pure-Python loop gained from as many processes just before the "
          "run; other jobs on the machine lower it)")
    print(f"\nruns agree point by point: {agree}; failed points: {len(first.failed)}")
    print(f"best by validation fit: {label(best.point)}, validation fit "
          f"{best.validation_fit_percent:.2f} %")
    print(f"test RMSE, as fitted on 75 % of the training record: {test_rmse(m, test):.3f} V")
    print(f"test RMSE, re-estimated on the whole training record: {test_rmse(refit, test):.3f} V")
    print(f"(published: {PUBLISHED['tanks']})")
    top = sorted((r for r in first if r.ok), key=lambda r: -r.validation_fit_percent)[:5]
    print("\ntop 5 by validation fit: " + "; ".join(
        f"{label(r.point)} {r.validation_fit_percent:.1f} %" for r in top))


if __name__ == "__main__":
    main()

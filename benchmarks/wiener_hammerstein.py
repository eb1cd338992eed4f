"""Wiener-Hammerstein (L-N-L) models on a synthetic system shaped like the WH 2009 circuit.

Usage (from the project root)::

    python benchmarks/wiener_hammerstein.py                 # 20,000 estimation samples
    python benchmarks/wiener_hammerstein.py --n-est 100000  # the benchmark's record length

The system (a stand-in for the Wiener-Hammerstein benchmark circuit of Schoukens, Suykens and
Ljung, 2009, built from its published description, not from its data): sampling at 51.2 kHz,

* G1: third-order Chebyshev type I low-pass, 0.5 dB ripple, cut-off 4.4 kHz;
* f: a diode-like soft knee, ``f(v) = v - 0.7 softplus(8 (v - 0.25)) / 8`` (slope 1 below
  0.25, 0.3 above);
* G2: third-order Chebyshev type II low-pass, 40 dB stop band from 5 kHz;

driven by Gaussian noise low-pass filtered at 10 kHz (rms 0.6), with white output noise of
1 mV rms (the noise floor of the test RMSE). Estimation and test records are independent
realisations; the test RMSE is of the free-run simulation from rest (the first 100 samples not
scored), as the benchmark is scored.

Printed: a table of test RMSE (mV) and estimation time for the linear OE model of the total
order, ``nlhw`` (5, 5, 1) with PWL(10) at both ends, and ``nlwh`` (4, 3, 0) + PWL(10) +
(4, 3, 0); the split ``nlwh`` chose.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.signal import butter, cheby1, cheby2, lfilter

import nlid

FS = 51200.0
NOISE = 1e-3  # output noise rms, V
SKIP = 100


def _f(v: np.ndarray) -> np.ndarray:
    return v - 0.7 * np.logaddexp(0.0, 8.0 * (v - 0.25)) / 8.0


def record(n: int, seed: int) -> tuple[nlid.IOData, np.ndarray]:
    """(noisy record, noise-free output) of the synthetic system."""
    rng = np.random.default_rng(seed)
    bu, au = butter(6, 10e3 / (FS / 2))
    u = lfilter(bu, au, rng.normal(size=n + 500))[500:]
    u *= 0.6 / np.std(u)
    b1, a1 = cheby1(3, 0.5, 4.4e3 / (FS / 2))
    b2, a2 = cheby2(3, 40.0, 5e3 / (FS / 2))
    y0 = lfilter(b2, a2, _f(lfilter(b1, a1, u)))
    y = y0 + NOISE * rng.normal(size=n)
    return nlid.IOData(y, u, 1 / FS, input_names=["u"], output_names=["y"]), y0


def _test_rmse(m: nlid.IOData, test: nlid.IOData) -> float:
    yhat = np.asarray(m.simulate(test).y).ravel()
    return float(np.sqrt(np.mean((test.y.ravel()[SKIP:] - yhat[SKIP:]) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-est", type=int, default=20000)
    ap.add_argument("--n-test", type=int, default=20000)
    ap.add_argument("--max-iter", type=int, default=300)
    args = ap.parse_args()
    est, _ = record(args.n_est, 0)
    test, _ = record(args.n_test, 1)
    fits = {
        "oe (7, 6, 0)": lambda: nlid.oe(est, (7, 6, 0), initial_state="zero",
                                        max_iter=args.max_iter),
        "nlhw (5, 5, 1) PWL(10)/PWL(10)": lambda: nlid.nlhw(
            est, (5, 5, 1), nlid.PiecewiseLinear(10), nlid.PiecewiseLinear(10),
            max_iter=args.max_iter, estimate_process_noise=False, progress=False),
        "nlwh (4, 3, 0) PWL(10) (4, 3, 0)": lambda: nlid.nlwh(
            est, (4, 3, 0), nlid.PiecewiseLinear(10), (4, 3, 0), max_iter=args.max_iter,
            progress=False),
    }
    rows = []
    for label, fit in fits.items():
        t0 = time.perf_counter()
        m = fit()
        rows.append((label, 1e3 * _test_rmse(m, test), time.perf_counter() - t0, m))
    print(f"synthetic Wiener-Hammerstein system, {args.n_est} estimation / {args.n_test} test "
          f"samples, noise floor {1e3 * NOISE:.2f} mV")
    print(f"| {'model':34s} | test RMSE (mV) | time (s) |")
    print(f"|{'-' * 36}|{'-' * 16}|{'-' * 10}|")
    for label, r, t, _ in rows:
        print(f"| {label:34s} | {r:14.3f} | {t:8.1f} |")
    print(rows[-1][3].report.termination)


if __name__ == "__main__":
    main()

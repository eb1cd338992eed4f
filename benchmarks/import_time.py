"""Start-up time: ``import nlid``, ``nlid --help``, ``nlid --version`` and the first use of a model.

Each row runs a fresh Python process and times it from the outside (interpreter start included),
best of ``--repeat`` runs; the first row is the bare interpreter for reference. ``import nlid``
loads JAX and the model families only when a name that needs them is first used, so the help and
the version answer without them; the last row pays for the whole package (fit and simulate a
small ARX model).

Run: ``python benchmarks/import_time.py [--repeat 5]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

FIRST_MODEL = (
    "import numpy as np, nlid\n"
    "rng = np.random.default_rng(0)\n"
    "u = rng.standard_normal(200)\n"
    "y = np.convolve(u, [0.0, 0.5, 0.25])[:200]\n"
    "m = nlid.arx(nlid.IOData(y, u, Ts=0.1), (1, 2, 1))\n"
    "m.simulate(u)\n"
)

CASES: list[tuple[str, list[str]]] = [
    ("python (interpreter only)", ["-c", "pass"]),
    ("import nlid", ["-c", "import nlid"]),
    ("nlid --help", ["-m", "nlid._cli", "--help"]),
    ("nlid --version", ["-m", "nlid._cli", "--version"]),
    ("first use of a model (arx fit + simulate)", ["-c", FIRST_MODEL]),
]


def best_time(args: list[str], repeat: int) -> float:
    """The shortest wall-clock time of ``repeat`` runs of ``python ARGS``, in seconds."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per case (best is shown)")
    opts = ap.parse_args()
    width = max(len(name) for name, _ in CASES)
    print(f"{'case':<{width}}  best of {opts.repeat} [s]")
    print(f"{'-' * width}  {'-' * 16}")
    for name, args in CASES:
        print(f"{name:<{width}}  {best_time(args, opts.repeat):16.2f}", flush=True)


if __name__ == "__main__":
    main()

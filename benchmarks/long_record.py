"""Long records in bounded memory: peak RSS of the 14-state EKF with ``store="none"``.

The record is generated in blocks and handed to ``nlid.run_filter`` as an iterator of
``(y, u)`` chunks, so neither the record (a 10 M x 2 float64 record is 160 MB, with the
states it would be 1.2 GB) nor any per-sample history is ever held whole. Each record length
runs in a fresh process, whose peak resident set size (``getrusage``) is reported next to the
throughput: flat peak memory means the filter's memory does not grow with the record.

Also ``nlid filter -`` over a generated stream of lines through a pipe: its RSS sampled from
``/proc`` at the start and at the end of the stream.

Run: ``python benchmarks/long_record.py`` (``--sizes 1000000 10000000``, ``--cli-lines 200000``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _child(n: int, chunk: int) -> None:
    """One run of ``n`` samples (in this process); prints a JSON line."""
    sys.path.insert(0, str(HERE))
    import jax

    import nlid
    from filters import EVERY, NU, NX, jax_functions, make_model

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    m = make_model()
    f, h = jax_functions(m)
    filt = nlid.ExtendedKalmanFilter(f, h, m["x0"], m["P0"], m["Q"], m["R"], nu=NU)

    def blocks(total: int, size: int = 50_000):
        rng = np.random.default_rng(0)
        for a in range(0, total, size):
            k = np.arange(a, min(total, a + size))
            u = (np.sin(k * 0.01) + 0.5 * rng.normal(size=k.size))[:, None]
            y = (0.1 * np.sin(k * 0.003) + 0.1 * rng.normal(size=k.size))[:, None]
            yield y, u

    # Compile outside the timing (a short run through the same chunk functions).
    nlid.run_filter(filt, blocks(2 * chunk + 10), correct_every=EVERY, store="none",
                    chunk_size=chunk)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t = time.perf_counter()
    s = nlid.run_filter(filt, blocks(n), correct_every=EVERY, store="none", chunk_size=chunk)
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(dict(n=n, seconds=dt, rss_before=rss0, rss_peak=rss, nx=NX,
                          ll=s.log_likelihood, finite=bool(np.all(np.isfinite(s.final_state))))))


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _cli(lines: int) -> dict:
    """``nlid filter -`` fed ``lines`` generated lines through a pipe; RSS along the stream."""
    import nlid

    with tempfile.TemporaryDirectory() as tmp:
        # A saved model is needed: a small ARX fit stands in (the command streams any model).
        rng = np.random.default_rng(0)
        u = rng.normal(size=500)
        y = np.convolve(u, [0, 0.5, 0.2])[:500] + 0.01 * rng.normal(size=500)
        path = Path(tmp) / "model.nlid"
        nlid.arx(nlid.IOData(y, u, 1.0), (2, 2, 1)).save(path)
        env = dict(os.environ)
        cli = "import sys; from nlid._cli import main; sys.exit(main(sys.argv[1:]))"
        proc = subprocess.Popen([sys.executable, "-c", cli, "filter", str(path), "-",
                                 "--quiet", "-o", os.devnull], stdin=subprocess.PIPE, env=env,
                                text=True)
        samples = []
        t = time.perf_counter()
        for k in range(lines):
            proc.stdin.write(f"{np.sin(k * 0.01):.6f},{np.cos(k * 0.003):.6f}\n")
            if k % (lines // 10) == lines // 20:
                proc.stdin.flush()
                samples.append((k, _rss_mb(proc.pid)))
        proc.stdin.close()
        proc.wait()
        dt = time.perf_counter() - t
    return dict(lines=lines, seconds=dt, rss=samples, rc=proc.returncode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1_000_000, 10_000_000])
    ap.add_argument("--chunk", type=int, default=8192)
    ap.add_argument("--cli-lines", type=int, default=200_000)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    opts = ap.parse_args()
    if opts.child:
        _child(opts.child, opts.chunk)
        return
    print(f"14-state EKF, store='none', chunk {opts.chunk:,} samples, correct every 10th")
    print(f"{'samples':>12}  {'steps/s':>10}  {'RSS after compile':>18}  {'peak RSS':>9}")
    for n in opts.sizes:
        out = subprocess.run([sys.executable, __file__, "--child", str(n), "--chunk",
                              str(opts.chunk)], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{n:>12,}  {n / r['seconds']:>10,.0f}  {r['rss_before']:>15.0f} MB  "
              f"{r['rss_peak']:>6.0f} MB")
    if opts.cli_lines:
        c = _cli(opts.cli_lines)
        rss = ", ".join(f"{k:,}: {v:.0f} MB" for k, v in c["rss"])
        print(f"\nnlid filter - over {c['lines']:,} piped lines ({c['lines'] / c['seconds']:,.0f} "
              f"lines/s, exit {c['rc']}); RSS at line {rss}")


if __name__ == "__main__":
    main()

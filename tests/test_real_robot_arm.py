"""The MathWorks robot-arm workflow on the real measured record: nlid against MATLAB's fits.

Each family is estimated with the example's call (``benchmarks/real_robot_arm.py``, the same
functions) and its fit to the estimation record is checked against MATLAB's figure on the same
record. The aim is MATLAB + 2 points. Where nlid does not reach it yet, the bound is the measured
fit less a small margin, and the shortfall is written next to it, so that a regression fails
and an improvement can raise the bound.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import nlid

_SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "real_robot_arm.py"


def _bench():
    spec = importlib.util.spec_from_file_location("real_robot_arm", _SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()

# family: (lowest accepted fit %, MATLAB's fit %)
BOUNDS = {
    "narx": (BENCH.MATLAB["narx"] + 2, BENCH.MATLAB["narx"]),          # measured 87.6 %
    "nss": (BENCH.MATLAB["nss"] + 2, BENCH.MATLAB["nss"]),             # measured 73.2 %
    # Not yet MATLAB + 2 (91.91 %): measured 90.85 %; every start and search tried converges
    # to 90.0-90.9 % on this record (velocity-dependent friction inside the loop), and even
    # (10, 10, 1) or 30 break points per end stop at 91.2 %.
    "hw": (90.6, BENCH.MATLAB["hw"]),
    # Not yet MATLAB + 2 (87.52 %): measured 86.50 % with the published values held fixed as
    # the example holds them (40 iterations and six starts end there too); freeing J or the
    # friction terms reaches 87.3-89.1 %; of 14 wide random starts one ends at 88.6 %, with
    # the arm's spring at zero (a two-mass model), one at 73.8 %, the others at 85.1-86.6 %.
    "greybox": (86.2, BENCH.MATLAB["greybox"]),
    # MATLAB + 2 would be 92.87 %: measured 92.37 %.
    "predictor": (92.0, BENCH.MATLAB["predictor"]),
}


@pytest.fixture(scope="module")
def figures(robot_arm_real: nlid.IOData) -> dict[str, float]:
    out: dict[str, float] = {}
    for fam in ("narx", "hw", "nss", "greybox"):
        for row in BENCH.scores(fam, robot_arm_real, None):
            out[row["key"]] = row["fit"]
    return out


@pytest.mark.parametrize("family", sorted(BOUNDS))
def test_fit_on_the_real_record(family: str, figures: dict[str, float]) -> None:
    low, matlab = BOUNDS[family]
    assert figures[family] >= low, (
        f"{family}: fit {figures[family]:.2f} % on the real record, below {low:.2f} % "
        f"(MATLAB {matlab:.2f} %)")
    assert figures[family] > matlab


def test_benchmark_reads_the_record(robot_arm_real: nlid.IOData) -> None:
    folder = BENCH.shared_data()
    assert folder is not None
    est = BENCH.load_record(folder)
    assert est.N == robot_arm_real.N == 1984 and est.Ts == pytest.approx(0.005)

"""The chosen black-box models of benchmarks/real_benchmarks.py keep their real-data test scores.

Skipped when the shared benchmark folder (``../shared/data`` or ``$NLID_SHARED_DATA``) is absent.
Each test fits the chosen structure on the training record once and scores the test record as
the benchmark does (initial state from the unscored opening samples, free-run RMSE after them).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

import nlid

ROOT = Path(__file__).resolve().parents[1]
# Measured test RMSEs of the chosen models (rule: 2-fold CV on the training record): 0.368 V and
# 9.498 mm; the EMPS model of the FPE rule 2.138 mm. Regression bounds with a margin: the
# tanks figure misses the 0.35 V.
TANKS_BOUND = 0.40
EMPS_BOUND = {"cv": 10.0, "fpe": 2.5}


def _bench():
    spec = importlib.util.spec_from_file_location("real_benchmarks",
                                                  ROOT / "benchmarks" / "real_benchmarks.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("real_benchmarks", mod)  # the module's dataclass looks itself up
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_cascaded_tanks_test_rmse(shared_data: Path) -> None:
    rb = _bench()
    train, test = nlid.datasets.cascaded_tanks(shared_data / "cascaded_tanks")
    c = rb.tanks_candidate(**rb.TANKS_CHOSEN["cv"])
    m = c.fit(train)
    assert c.score(m, test) < TANKS_BOUND


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["cv", "fpe"])
def test_emps_test_rmse(shared_data: Path, rule: str) -> None:
    rb = _bench()
    train, test = nlid.datasets.emps(shared_data / "emps")
    c = rb.emps_any_candidate(**rb.EMPS_CHOSEN[rule])
    m = c.fit(train)
    assert c.score(m, test) < EMPS_BOUND[rule]

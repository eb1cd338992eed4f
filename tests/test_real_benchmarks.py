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
# Measured test RMSEs of the chosen models: 0.658 V and 8.835 mm. These are regression bounds
# with a margin, NOT the targets (0.35 V, 4.0 mm), which these models do not reach.
TANKS_TARGET = 0.70
EMPS_TARGET = 9.5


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
    c = rb.tanks_candidate(**rb.TANKS_CHOSEN)
    m = c.fit(train)
    assert c.score(m, test) < TANKS_TARGET


@pytest.mark.slow
def test_emps_test_rmse(shared_data: Path) -> None:
    rb = _bench()
    train, test = nlid.datasets.emps(shared_data / "emps")
    c = rb.emps_candidate(**rb.EMPS_CHOSEN)
    m = c.fit(train)
    assert c.score(m, test) < EMPS_TARGET

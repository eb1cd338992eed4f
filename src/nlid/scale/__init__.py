"""Many fits at once: structure sweeps run as Dask tasks (``nlid.sweep``)."""

from ._result import SweepResult, SweepRow
from ._sweep import sweep

__all__ = ["sweep", "SweepResult", "SweepRow"]

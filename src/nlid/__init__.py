"""nlid: nonlinear system identification and online state estimation in JAX.

Everything public is importable from here; the folders behind it (``data``, ``core``, ``blocks``,
``narx``, ``hw``, ``nss``, ``greybox``, ``filters``, ``scale``) hold private modules whose layout
may change.

Importing nlid switches JAX to 64-bit floats for the whole process (``jax_enable_x64``).
Identification and Kalman filtering need it: Gauss-Newton normal equations, covariance updates
and long simulations lose several digits in float32, and the user's own model functions must
create float64 arrays too, which a setting scoped to nlid's calls could not guarantee (JAX traces
functions lazily, after such a scope has ended). Code that needs float32 can pass
``dtype=jnp.float32`` explicitly.
"""

import jax as _jax

# Set before any submodule creates an array.
_jax.config.update("jax_enable_x64", True)

# data and metrics
from .data._data import IOData as IOData
from .data._data import Normalizer as Normalizer
from .data._data import merge as merge
from .data._metrics import aic as aic
from .data._metrics import aicc as aicc
from .data._metrics import bic as bic
from .data._metrics import fit_percent as fit_percent
from .data._metrics import fpe as fpe
from .data._metrics import mse as mse
from .data._metrics import nrmse as nrmse
from .data._metrics import rmse as rmse

# resampling and plots
from .data._plotting import plot_data as plot_data
from .data._resample import resample as resample

# the state-space hand-off and the state estimators
from .filters._common import FilterDivergedError as FilterDivergedError
from .filters._common import NotPositiveDefiniteError as NotPositiveDefiniteError
from .filters._estimator import estimator as estimator
from .filters._export import export_filter as export_filter
from .filters._kalman import ExtendedKalmanFilter as ExtendedKalmanFilter
from .filters._kalman import UnscentedKalmanFilter as UnscentedKalmanFilter
from .filters._measurement import Measurement as Measurement
from .filters._particle import ParticleFilter as ParticleFilter
from .filters._runner import FilterResult as FilterResult
from .filters._runner import run_filter as run_filter
from .filters._smoother import SmootherResult as SmootherResult
from .filters._smoother import rts_smooth as rts_smooth
from .filters._tune import tune_noise as tune_noise
from .core._statespace import StateSpaceForm as StateSpaceForm

# judging, saving and shared blocks
from .core._compare import CompareResult as CompareResult
from .core._compare import compare as compare
from .blocks._mlp import MLP as MLP
from .core._report import EstimationReport as EstimationReport
from .core._failure import EstimationError as EstimationError
from .core._failure import EstimationWarning as EstimationWarning
from .core._serialize import load as load

# nonlinear ARX
from .blocks._mapping import LinearFcn as LinearFcn
from .blocks._mapping import NetworkFcn as NetworkFcn
from .blocks._mapping import OutputFunction as OutputFunction
from .blocks._mapping import SigmoidNetwork as SigmoidNetwork
from .blocks._mapping import WaveletNetwork as WaveletNetwork
from .narx._model import NonlinearARX as NonlinearARX
from .narx._estimate import nlarx as nlarx
from .narx._regressors import CustomRegressor as CustomRegressor
from .narx._regressors import LinearRegressor as LinearRegressor
from .narx._regressors import PolynomialRegressor as PolynomialRegressor

# linear models and Hammerstein-Wiener
from .hw._model import HammersteinWiener as HammersteinWiener
from .hw._model import nlhw as nlhw
from .hw._linear import PolynomialModel as PolynomialModel
from .hw._linear import arx as arx
from .hw._linear import oe as oe
from .hw._nonlinearities import DeadZone as DeadZone
from .hw._nonlinearities import NetworkNonlinearity as NetworkNonlinearity
from .hw._nonlinearities import PiecewiseLinear as PiecewiseLinear
from .hw._nonlinearities import Polynomial1D as Polynomial1D
from .hw._nonlinearities import Saturation as Saturation
from .hw._nonlinearities import StaticNonlinearity as StaticNonlinearity
from .hw._nonlinearities import UnitGain as UnitGain

# neural state space
from .nss._lagged import lagged_states as lagged_states
from .nss._model import NeuralStateSpace as NeuralStateSpace
from .nss._estimate import nlssest as nlssest

# grey box
from . import models as models
from .greybox._model import GreyBox as GreyBox
from .greybox._signals import Interpolant as Interpolant
from .greybox._signals import MeasuredOutput as MeasuredOutput
from .greybox._simulate import SimulationError as SimulationError
from .greybox._model import predictor_form as predictor_form
from .greybox._estimate import nlgreyest as nlgreyest
from .greybox._parameters import Parameter as Parameter

# many fits at once
from .scale._result import SweepResult as SweepResult
from .scale._result import SweepRow as SweepRow
from .scale._sweep import sweep as sweep

# ready-made models and data sets
from . import datasets as datasets

from .core._version import __version__ as __version__

"""``nlid.estimator``: build a filter from a model's state-space form."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core._statespace import StateSpaceForm
from ._fleet import FilterFleet, make_fleet
from ._kalman import ExtendedKalmanFilter, UnscentedKalmanFilter
from ._particle import ParticleFilter

__all__ = ["estimator"]

_KINDS = ("ekf", "ukf", "pf")
_UNSET = object()


def estimator(
    model: Any, kind: str = "ekf", **options: Any
) -> ExtendedKalmanFilter | UnscentedKalmanFilter | ParticleFilter | FilterFleet:
    """A state estimator for an identified model or a :class:`nlid.StateSpaceForm`.

    Args:
        model: a :class:`nlid.StateSpaceForm`, or any object with a ``state_space()`` method
            returning one (every identified nlid model). A list of them gives a
            :class:`FilterFleet`: units of one structure (the same ``f``/``h`` program and
            sizes) that differ in ``x0``, ``P0``, ``Q``, ``R``, ``S`` and in the arrays their
            functions capture (identified parameters), run and stepped as one batched
            computation. ``x0``, ``P0``, ``Q``, ``R``, ``S`` options may then be lists (one
            value per unit); a particle fleet's ``key`` seed gives unit ``i`` the key
            ``jax.random.fold_in(jax.random.PRNGKey(key), i)``.
        kind: ``"ekf"`` (:class:`ExtendedKalmanFilter`), ``"ukf"``
            (:class:`UnscentedKalmanFilter`) or ``"pf"`` (a :class:`ParticleFilter` of the
            Gaussian model, see :meth:`ParticleFilter.gaussian`: the bootstrap filter, or
            with ``proposal="linearized"`` the linearised optimal proposal for forms with
            many precise outputs).
        **options: passed to the filter's constructor. ``x0``, ``P0``, ``Q``, ``R`` and ``S``
            override the state-space form's values (``S=None`` ignores its cross-covariance).
            ``P0`` defaults to the form's ``P0`` or, if it has none, to the identity (MATLAB's
            default ``StateCovariance = 1``).

    Raises:
        TypeError: ``model`` has no state-space form.
        ValueError: an unknown ``kind``, or ``x0`` of the wrong length (and the filter's own
            checks of the options); for a list, units of different structure (the message
            names the first unit and what differs).

    Returns:
        The filter, initialised at ``x0`` with covariance ``P0``. Its attribute ``form`` holds
        the state-space form it was built from: :func:`nlid.run_filter` checks IOData against
        the form's sample time and channel names.

    Example:
        >>> import numpy as np, nlid
        >>> from scipy.signal import lfilter
        >>> u = np.random.default_rng(2).normal(size=100)
        >>> y = lfilter([0, 0.5], [1, -0.7], u)
        >>> ekf = nlid.estimator(nlid.arx(nlid.IOData(y, u, 0.1), (1, 1, 1)).state_space(), "ekf")
        >>> for k in range(50):  # online: correct with y(k), then predict x(k+1)
        ...     _ = ekf.correct([y[k]], [u[k]])
        ...     _ = ekf.predict([u[k]])
        >>> ekf.state.shape
        (1,)
    """
    if isinstance(model, (list, tuple)):
        if not isinstance(kind, str) or kind.lower() not in _KINDS:
            raise ValueError(f"'kind' must be one of {_KINDS}; got {kind!r}")
        return make_fleet(list(model), kind.lower(), **options)
    if isinstance(model, StateSpaceForm):
        ss = model
    elif callable(getattr(model, "state_space", None)):
        ss = model.state_space()
        if not isinstance(ss, StateSpaceForm):
            raise TypeError(f"{type(model).__name__}.state_space() must return an "
                            f"nlid.StateSpaceForm; got {type(ss).__name__}")
    else:
        raise TypeError(
            "'model' must be an nlid.StateSpaceForm or have a state_space() method; got "
            f"{type(model).__name__}"
        )
    if not isinstance(kind, str) or kind.lower() not in _KINDS:
        raise ValueError(f"'kind' must be one of {_KINDS}; got {kind!r}")
    kind = kind.lower()
    x0 = options.pop("x0", ss.x0)
    if x0 is not None and np.ndim(x0) == 1 and np.shape(x0)[0] != ss.nx:
        raise ValueError(f"'x0' must have {ss.nx} element(s), one per state of the model "
                         f"({ss.nx} states); got {np.shape(x0)[0]}")
    P0 = options.pop("P0", None)
    if P0 is None:
        P0 = ss.P0 if ss.P0 is not None else np.eye(ss.nx)
    Q = options.pop("Q", ss.Q)
    R = options.pop("R", ss.R)
    S = options.pop("S", _UNSET)
    S = ss.S if S is _UNSET else S
    options.setdefault("nu", ss.nu)
    filt: ExtendedKalmanFilter | UnscentedKalmanFilter | ParticleFilter
    if kind == "ekf":
        filt = ExtendedKalmanFilter(ss.f, ss.h, x0, P0, Q, R, S, **options)
    elif kind == "ukf":
        filt = UnscentedKalmanFilter(ss.f, ss.h, x0, P0, Q, R, S, **options)
    else:
        filt = ParticleFilter.gaussian(ss.f, ss.h, x0, P0, Q, R, S, **options)
    # run_filter checks data against the form's sample time and channel names.
    filt.form = ss  # type: ignore[union-attr]
    return filt

"""Small-matrix linear algebra for filter steps that run batched (``vmap``-ed over many units).

A single filter and a batched one want different code for the same products. For one filter,
XLA on CPU runs every ``dot`` as a separate library call whose fixed cost dominates a 14×14
product, so :func:`nlid.filters._common.mm` writes it as a broadcast multiply-and-sum. Under
``vmap`` that multiply-and-sum becomes a (batch, n, n, n) temporary streamed through memory,
while a ``dot`` becomes one batched ``dot_general`` call whose fixed cost is shared by the whole
batch (measured on a 128-unit tile of 14×14 covariances: ``F P Fᵀ`` about 10x faster as a dot).

LAPACK's QR (``jnp.linalg.qr``) under ``vmap`` is one library call per matrix; for the 14×43
arrays of a square-root UKF step it is the largest cost of the step. :func:`tria_gram` reaches
the same factor by one batched product and a Cholesky factorisation of the 14×14 result (measured
on a 128-unit tile: 1.4 µs against 4 µs per unit and step; the same Householder QR or Cholesky
written as unrolled column steps of vector operations was slower than either, 2.6–19 µs, as its
temporaries over the tile do not stay in cache).
"""

from __future__ import annotations

import jax

__all__ = ["bmm", "tria_gram"]


def bmm(A: jax.Array, B: jax.Array) -> jax.Array:
    """Matrix product ``A @ B`` as a ``dot`` (for code that runs under ``vmap``).

    Args:
        A: (n, k) matrix.
        B: (k, m) matrix (or (k,) vector).

    Returns:
        ``A @ B``.

    Example:
        >>> import jax.numpy as jnp
        >>> bmm(jnp.eye(2), jnp.ones((2, 3))).shape
        (2, 3)
    """
    return A @ B


def tria_gram(A: jax.Array, C: jax.Array | None = None) -> jax.Array:
    """The lower Cholesky factor ``L`` (n, n) of ``A Aᵀ + C``, for ``A`` of shape (n, m).

    With ``C = Lc Lcᵀ`` this is the same ``L Lᵀ`` as :func:`nlid.filters._common.tria` of
    ``[A, Lc]`` (to rounding; this ``L`` has a positive diagonal, a QR factor may differ from it
    by column signs), but only for a positive definite result: a singular ``A Aᵀ + C`` gives
    NaN. The caller uses it where ``C`` is positive definite (a nonsingular process noise).

    Args:
        A: (n, m) array.
        C: (n, n) symmetric positive semi-definite matrix added to the Gram matrix, or ``None``.

    Returns:
        The (n, n) lower-triangular factor.

    Example:
        >>> import jax.numpy as jnp
        >>> float(tria_gram(jnp.array([[3.0, 4.0]]))[0, 0])
        5.0
    """
    G = A @ A.T
    # Only the lower triangle is read (no symmetrising pass: measured 20 % of the factor's cost).
    return jax.lax.linalg.cholesky(G if C is None else G + C, symmetrize_input=False)

"""The small-matrix algebra of batched filter steps against NumPy's, alone and under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlid  # noqa: F401  (switches JAX to float64)
from nlid.filters._batched_linalg import bmm, tria_gram
from nlid.filters._common import tria


def test_bmm_is_the_matrix_product_under_vmap():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(5, 14, 14)), rng.normal(size=(5, 14, 3))
    got = np.asarray(jax.vmap(bmm)(jnp.asarray(A), jnp.asarray(B)))
    np.testing.assert_allclose(got, A @ B, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n, m", [(14, 29), (3, 1), (1, 1), (6, 13)])
def test_tria_gram_is_the_cholesky_factor_of_the_gram_matrix_plus_c(n, m):
    rng = np.random.default_rng(n + m)
    A = rng.normal(size=(4, n, m))
    G = rng.normal(size=(4, n, n))
    C = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(n)
    L = np.asarray(jax.vmap(tria_gram)(jnp.asarray(A), jnp.asarray(C)))
    M = A @ np.swapaxes(A, 1, 2) + C
    np.testing.assert_allclose(L, np.linalg.cholesky(M), rtol=0, atol=1e-12)
    assert np.all(np.triu(L[0], 1) == 0) and np.all(np.diagonal(L, axis1=1, axis2=2) > 0)
    # The same L Lᵀ as the QR-based factor of [A, chol(C)] that the single filter uses.
    Lc = np.linalg.cholesky(C)
    Lqr = np.asarray(jax.vmap(tria)(jnp.asarray(np.concatenate([A, Lc], axis=2))))
    np.testing.assert_allclose(L @ np.swapaxes(L, 1, 2), Lqr @ np.swapaxes(Lqr, 1, 2),
                               rtol=0, atol=1e-11)


def test_tria_gram_without_c_and_singular_gives_nan():
    A = np.array([[3.0, 4.0], [0.0, 1.0]])
    np.testing.assert_allclose(np.asarray(tria_gram(jnp.asarray(A))),
                               np.linalg.cholesky(A @ A.T), atol=1e-12)
    # A rank-deficient Gram matrix is not factored (NaN), unlike the QR-based factor.
    assert not np.all(np.isfinite(np.asarray(tria_gram(jnp.ones((2, 3))))))

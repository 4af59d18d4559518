"""The lowest eigenpairs of a symmetric pencil ``(A, B)`` by LOBPCG, from a seeded start.

Shared by the stability judgement (:meth:`optimize.tangent.TangentModes.lowest`: ``(K_t,
K_0)`` of a design at a state) and the HMPS arc length's bifurcation test
(:meth:`hmps.HMPSBackend.limit_point`), so that both start, stop and sort alike.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.sparse.linalg as sla


def start_block(
    n: int, k: int, rng: np.random.Generator, start: np.ndarray | None = None, mix: float = 0.5
) -> np.ndarray:
    """LOBPCG's starting block, shape (n, k): unit random columns from ``rng``; where ``start``
    gives a column (shape (n,) or (n, j), earlier modes), that column normalised plus ``mix`` x
    the random one, so that a start that is exactly symmetric does not keep the iteration out
    of the antisymmetric modes a symmetric structure buckles in."""
    X = rng.standard_normal((n, k))
    X /= np.linalg.norm(X, axis=0)
    if start is not None and start.shape[0] == n:
        S = start.reshape(n, -1)
        for j in range(min(k, S.shape[1])):
            norm = float(np.linalg.norm(S[:, j]))
            if norm > 0:
                X[:, j] = S[:, j] / norm + mix * X[:, j]
    return X


def lowest_eigenpairs(
    A: Any, B: Any, X: np.ndarray, M: Any = None, tol: float = 1e-3, maxiter: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """The ``X.shape[1]`` lowest eigenpairs of ``A v = mu B v`` (LOBPCG, ``M`` its preconditioner).

    Parameters
    ----------
    A, B : sparse matrix or LinearOperator, shape (n, n)
        Symmetric; ``B`` positive definite.
    X : ndarray, shape (n, k)
        The starting block (:func:`start_block`).
    M : LinearOperator, optional
        An approximation of ``A^-1`` (or ``B^-1``).
    tol, maxiter
        LOBPCG's absolute residual tolerance (scale the pencil to order 1) and iteration cap;
        at the cap the best pair found is returned (LOBPCG's warning silenced).

    Returns
    -------
    values : ndarray, shape (k,)
        Ascending.
    vectors : ndarray, shape (n, k)
        ``B``-orthonormal, in the order of ``values``.
    """
    with warnings.catch_warnings():
        # lobpcg warns when it stops at maxiter; the result is still the best found
        warnings.simplefilter("ignore")
        vals, vecs = sla.lobpcg(A, X, B=B, M=M, largest=False, tol=tol, maxiter=maxiter)
    order = np.argsort(vals)
    return np.asarray(vals)[order], np.asarray(vecs)[:, order]


__all__ = ["lowest_eigenpairs", "start_block"]

"""Continuous-time LQR gains from the algebraic Riccati equation (scipy's Schur solver)."""

from __future__ import annotations

import numpy as np
import scipy.linalg


class RiccatiError(ValueError):
    """The CARE has no stabilising solution for (A, B, Q, R)."""


def lqr_gain(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """K = R⁻¹BᵀP and P, P the stabilising solution of AᵀP + PA − PBR⁻¹BᵀP + Q = 0.

    A: (n, n), B: (n, m), Q: (n, n) ≽ 0, R: (m, m) ≻ 0 → K: (m, n), P: (n, n). Raises
    :class:`RiccatiError` when the pair is not stabilisable or the solve fails, rather than
    returning a useless gain.
    """
    n, m = B.shape
    if A.shape != (n, n) or Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"need A ({n}, {n}), Q ({n}, {n}), R ({m}, {m}) for B of shape {B.shape}")
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise RiccatiError("A or B is not finite")
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise RiccatiError(f"the Riccati solve failed ({e})") from None
    K = np.linalg.solve(R, B.T @ P)
    closed = np.linalg.eigvals(A - B @ K)
    if not (np.isfinite(P).all() and (closed.real < 0).all()):
        raise RiccatiError("no stabilising solution: (A, B) is not stabilisable")
    return K, P

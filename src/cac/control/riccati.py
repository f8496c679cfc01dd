"""Continuous-time LQR gains from the algebraic Riccati equation (CARE).

:func:`lqr_gains` solves a batch of CAREs at once through the matrix sign function of their
Hamiltonians (batched inverses, no loop over the batch); :func:`lqr_gain` is scipy's Schur
solver for one, the reference the batched solver is tested against and the fallback for a
pair the batched solve does not certify.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

SIGN_ITERATIONS = 60
"""Cap on the scaled Newton iterations of the sign function (well-posed CAREs take ~10)."""
SIGN_TOLERANCE = 1e-12
"""Relative change of the iterate below which the sign function has converged."""
RESIDUAL_TOLERANCE = 1e-8
"""Relative CARE residual above which a batched solution is not accepted."""
HURWITZ_MARGIN = 1e-9
"""A − BK counts as Hurwitz when every eigenvalue's real part is below −margin · (1 + ‖A‖_F):
a pair without a stabilising solution (an undamped mode B cannot reach) otherwise passes with
eigenvalues at ±1e-16 and a huge P."""


def is_hurwitz(closed: np.ndarray, A: np.ndarray) -> bool:
    """Every eigenvalue of ``closed`` has real part below −HURWITZ_MARGIN · (1 + ‖A‖_F)."""
    bound = -HURWITZ_MARGIN * (1.0 + float(np.linalg.norm(A)))
    return bool((np.linalg.eigvals(closed).real < bound).all())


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
    if not (np.isfinite(P).all() and is_hurwitz(A - B @ K, A)):
        raise RiccatiError("no stabilising solution: (A, B) is not stabilisable")
    return K, P


def lqr_gains(A: Tensor, B: Tensor, Q: Tensor, R: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """K = R⁻¹BᵀP for a batch of CAREs AᵀP + PA − PBR⁻¹BᵀP + Q = 0, in float64.

    A: (N, n, n), B: (N, n, m), Q: (n, n) ≻ 0, R: (m, m) ≻ 0 → K: (N, m, n), P: (N, n, n) and
    ok: (N,) bool. P comes from the sign function S of the Hamiltonian H = [[A, −G], [−Q, −Aᵀ]],
    G = BR⁻¹Bᵀ, by Newton's iteration Z ← (cZ + (cZ)⁻¹)/2 with determinant scaling
    c = |det Z|^(−1/2n); the stabilising P then solves [S₁₂; S₂₂ + I] P = −[S₁₁ + I; S₂₁]
    (Roberts; Byers). ``ok`` holds where P is finite, its relative CARE residual is below
    ``RESIDUAL_TOLERANCE`` and A − BK is Hurwitz (by ``HURWITZ_MARGIN``); elsewhere (a pair
    that is not stabilisable, or one too close to it for the iteration) K and P are not to be
    used.
    """
    A, B = A.double(), B.double()
    Q, R = Q.double(), R.double()
    N, n, _ = A.shape
    if N == 0:
        return A.new_zeros(0, B.shape[-1], n), A.new_zeros(0, n, n), torch.ones(0, dtype=torch.bool)
    G = B @ torch.linalg.solve(R, B.transpose(-1, -2))
    H = torch.cat(
        (torch.cat((A, -G), -1), torch.cat((-Q.expand(N, n, n), -A.transpose(-1, -2)), -1)), -2
    )
    Z = H
    active = torch.ones(N, dtype=torch.bool)
    for _ in range(SIGN_ITERATIONS):
        # Only rows still converging are iterated, so one pair that never converges (an
        # eigenvalue of H on the imaginary axis) does not make the whole batch run the cap.
        rows = active.nonzero().flatten()
        Z_rows = Z[rows]
        _, logdet = torch.linalg.slogdet(Z_rows)
        c = torch.exp(-logdet / (2 * n))[:, None, None]
        # A singular iterate gives inf/NaN in its own row only, which the checks below reject.
        Z_next = 0.5 * (c * Z_rows + torch.linalg.inv_ex(Z_rows).inverse / c)
        change = (Z_next - Z_rows).flatten(1).norm(dim=1) / Z_next.flatten(1).norm(dim=1)
        Z = Z.index_copy(0, rows, Z_next)
        active = active.index_copy(0, rows, change > SIGN_TOLERANCE)
        if not bool(active.any()):
            break
    eye = torch.eye(n, dtype=A.dtype)
    finite = torch.isfinite(Z).flatten(1).all(dim=1)
    Z_ok = torch.where(finite[:, None, None], Z, torch.zeros_like(Z))
    S11, S12, S21, S22 = Z_ok[:, :n, :n], Z_ok[:, :n, n:], Z_ok[:, n:, :n], Z_ok[:, n:, n:]
    P = torch.linalg.lstsq(torch.cat((S12, S22 + eye), -2), -torch.cat((S11 + eye, S21), -2))
    P = 0.5 * (P.solution + P.solution.transpose(-1, -2))
    K = torch.linalg.solve(R, B.transpose(-1, -2) @ P)
    AtP = A.transpose(-1, -2) @ P
    residual = AtP + AtP.transpose(-1, -2) - P @ G @ P + Q
    scale = AtP.flatten(1).norm(dim=1) + (P @ G @ P).flatten(1).norm(dim=1) + Q.norm()
    ok = finite & torch.isfinite(P).flatten(1).all(dim=1)
    ok &= residual.flatten(1).norm(dim=1) <= RESIDUAL_TOLERANCE * scale
    closed = torch.linalg.eigvals(torch.where(ok[:, None, None], A - B @ K, -eye))
    bound = -HURWITZ_MARGIN * (1.0 + A.flatten(1).norm(dim=1))
    ok &= (closed.real < bound[:, None]).all(dim=1)
    return K, P, ok

"""The per-knot control QP of the DDP: a few controls, a handful of affine rows.

Notation (n controls, m rows, both small: n = nu, m = 2 nu + the foot rows)::

    minimise   x'H x / 2 + g'x        H (n, n) positive definite
    subject to A x <= b               A (m, n), b (m,)

The unconstrained minimiser is ``x0 = -H^-1 g``. With a working set W of rows
held as equalities the KKT conditions give

    lam_W = M_W^-1 (A_W x0 - b_W),   x = x0 - (H^-1 A_W') lam_W,   M = A H^-1 A'

and a candidate is the optimum when it meets every row and ``lam_W >= 0``: the
problem is strictly convex, so the first such candidate is the unique minimiser.
With n controls at most n rows are independent, so enumerating the working sets
of size 1..n, all of one size at once, finds it exactly, with no cycling; for
the DDP's two controls and seven rows that is 28 candidates, a few numpy calls.

The same working set also gives the sensitivity of the solution to rows whose
right-hand side moves affinely with a parameter (the state deviation of eq. 5):
:func:`active_set_law` projects any affine law onto the active rows.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = ["SmallQpSolution", "active_set_law", "solve_small_qp"]

_TOL = 1e-9
"""Relative tolerance on the rows and on the multipliers' sign."""


@dataclass(frozen=True)
class SmallQpSolution:
    """The minimiser and its active rows.

    Attributes:
        x: (n,) the minimiser.
        active: (s,) indices of the rows held as equalities (s <= n).
        lam: (s,) their multipliers, all >= 0.
    """

    x: np.ndarray
    active: np.ndarray
    lam: np.ndarray


@cache
def _working_sets(m: int, size: int) -> np.ndarray:
    """All working sets (C(m, size), size) of ``size`` rows out of m."""
    return np.array(list(itertools.combinations(range(m), size)), dtype=np.intp)


def solve_small_qp(
    H: np.ndarray,
    H_inv: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    guess: np.ndarray | None = None,
) -> SmallQpSolution | None:
    """Minimise ``x'Hx/2 + g'x`` over ``A x <= b`` by enumerating working sets.

    Args:
        H: (n, n) the positive-definite Hessian. H_inv: (n, n) its inverse.
        g: (n,) gradient. A: (m, n) rows. b: (m,) right-hand sides.
        guess: A working set to try first (the last one at the same knot, say);
            when it meets the optimality conditions nothing else is tried.

    Returns:
        The solution, or None when no working set meets every row (the rows
        are infeasible, or degenerate beyond the tolerance).
    """
    m, n = A.shape
    x0 = -H_inv @ g
    slack = _TOL * (1.0 + np.abs(b))
    r = A @ x0 - b
    if np.all(r <= slack):
        return SmallQpSolution(x0, np.zeros(0, dtype=np.intp), np.zeros(0))
    HA = H_inv @ A.T
    if guess is not None and 0 < guess.size <= n:
        HA_w = HA[:, guess]
        try:
            lam = np.linalg.solve(A[guess] @ HA_w, r[guess])
        except np.linalg.LinAlgError:
            lam = None
        if lam is not None and np.all(lam >= -_TOL):
            x = x0 - HA_w @ lam
            if np.all(A @ x - b <= slack):
                return SmallQpSolution(x, guess, np.maximum(lam, 0.0))
    M = A @ HA
    scale = np.abs(np.diag(M))
    for size in range(1, min(n, m) + 1):
        sets = _working_sets(m, size)
        Ms = M[sets[:, :, None], sets[:, None, :]]
        det = np.linalg.det(Ms)
        ok = np.abs(det) > 1e-12 * np.prod(scale[sets], axis=1)
        if not ok.any():
            continue
        sets = sets[ok]
        lam = np.linalg.solve(Ms[ok], r[sets][:, :, None])[:, :, 0]
        X = x0 - np.einsum("jcs,cs->cj", HA[:, sets], lam)
        excess = X @ A.T - b
        feasible = np.all(excess <= slack, axis=1) & np.all(lam >= -_TOL, axis=1)
        if feasible.any():
            values = 0.5 * np.einsum("ij,ij->i", X @ H, X) + X @ g
            best = int(np.argmin(np.where(feasible, values, np.inf)))
            return SmallQpSolution(X[best], sets[best], np.maximum(lam[best], 0.0))
    return None


def active_set_law(
    H_inv: np.ndarray, A: np.ndarray, free: np.ndarray, rhs: np.ndarray, active: np.ndarray
) -> np.ndarray:
    """Project affine laws onto the active rows: ``A_W Y = rhs_W`` at least Hessian cost.

    ``Y = Y_free - H^-1 A_W' M_W^-1 (A_W Y_free - rhs_W)``: for the feedforward
    column it is the QP's solution, for the feedback columns the sensitivity of
    that solution to the state when the active rows' right-hand sides move with
    it (eq. 5 with the working set held).

    Args:
        H_inv: (n, n). A: (m, n). free: (n, c) the unconstrained laws.
        rhs: (m, c) the rows' right-hand sides. active: (s,) the working set.

    Returns:
        (n, c) the constrained laws.
    """
    if active.size == 0:
        return free
    A_w = A[active]
    HA = H_inv @ A_w.T
    return free - HA @ np.linalg.solve(A_w @ HA, A_w @ free - rhs[active])

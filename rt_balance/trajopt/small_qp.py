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
of size 1..n, smallest first, finds it exactly, with no cycling; for the DDP's
two controls and seven rows that is 28 candidates.

The same working set also gives the sensitivity of the solution to rows whose
right-hand side moves affinely with a parameter (the state deviation of eq. 5):
:func:`active_set_law` projects any affine law onto the active rows.

The kernels (``qp_kernel``, ``law_kernel``) are compiled by numba: the DDP's
backward pass calls them from its own compiled loop over the knots
(:mod:`rt_balance.trajopt.ddp`), where a Python call per knot would cost more
than the QP itself. Every matrix is a few rows, so plain loops beat LAPACK here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

__all__ = [
    "SmallQpSolution",
    "active_set_law",
    "law_kernel",
    "qp_kernel",
    "solve_small_qp",
]

_TOL = 1e-9
"""Relative tolerance on the rows and on the multipliers' sign."""

_DEGENERATE = 1e-12
"""A working set whose ``det M_W`` is below this times the product of its diagonal
scales is skipped as degenerate (dependent rows)."""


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


@numba.njit(cache=True)
def _lu_solve(M: np.ndarray, R: np.ndarray) -> float:
    """Solve ``M Z = R`` in place (R (s, c) becomes Z) by Gaussian elimination.

    Partial pivoting; M (s, s) is overwritten. Returns ``det M`` (0 when singular,
    R then left partly eliminated).
    """
    s = M.shape[0]
    c = R.shape[1]
    det = 1.0
    for j in range(s):
        p = j
        for i in range(j + 1, s):
            if abs(M[i, j]) > abs(M[p, j]):
                p = i
        if M[p, j] == 0.0:
            return 0.0
        if p != j:
            det = -det
            for t in range(s):
                M[j, t], M[p, t] = M[p, t], M[j, t]
            for t in range(c):
                R[j, t], R[p, t] = R[p, t], R[j, t]
        det *= M[j, j]
        for i in range(j + 1, s):
            f = M[i, j] / M[j, j]
            for t in range(j, s):
                M[i, t] -= f * M[j, t]
            for t in range(c):
                R[i, t] -= f * R[j, t]
    for j in range(s - 1, -1, -1):
        for t in range(c):
            acc = R[j, t]
            for i in range(j + 1, s):
                acc -= M[j, i] * R[i, t]
            R[j, t] = acc / M[j, j]
    return det


@numba.njit(cache=True)
def _candidate(
    H: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    x0: np.ndarray,
    r: np.ndarray,
    HA: np.ndarray,
    M: np.ndarray,
    slack: np.ndarray,
    rows: np.ndarray,
    size: int,
    threshold: float,
    x: np.ndarray,
    lam: np.ndarray,
) -> float:
    """The KKT point of working set ``rows[:size]`` into x, lam; its value, or inf.

    inf when ``|det M_W| <= threshold`` (degenerate), a multiplier is negative or
    a row is broken beyond the slack.
    """
    n = x0.shape[0]
    m = b.shape[0]
    Ms = np.empty((size, size))
    R = np.empty((size, 1))
    for i in range(size):
        R[i, 0] = r[rows[i]]
        for j in range(size):
            Ms[i, j] = M[rows[i], rows[j]]
    det = _lu_solve(Ms, R)
    if not abs(det) > threshold:
        return np.inf
    for i in range(size):
        lam[i] = R[i, 0]
        if not lam[i] >= -_TOL:
            return np.inf
    for i in range(n):
        acc = x0[i]
        for j in range(size):
            acc -= HA[i, rows[j]] * lam[j]
        x[i] = acc
    for i in range(m):
        acc = -b[i]
        for j in range(n):
            acc += A[i, j] * x[j]
        if not acc <= slack[i]:
            return np.inf
    value = 0.0
    for i in range(n):
        acc = g[i]
        for j in range(n):
            acc += 0.5 * H[i, j] * x[j]
        value += acc * x[i]
    return value


@numba.njit(cache=True)
def qp_kernel(
    H: np.ndarray,
    H_inv: np.ndarray,
    g: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    guess: np.ndarray,
    n_guess: int,
    x: np.ndarray,
    active: np.ndarray,
    lam: np.ndarray,
) -> int:
    """Compiled :func:`solve_small_qp`: the minimiser into x (n,), its rows into active, lam.

    Args:
        H, H_inv: (n, n). g: (n,). A: (m, n). b: (m,).
        guess: working set tried first (its first ``n_guess`` entries; 0: none).
        x: (n,) out. active, lam: (>= n,) out, their first s entries set.

    Returns:
        s, the number of active rows (0 when the unconstrained minimiser meets
        every row), or -1 when no working set meets every row.
    """
    m, n = A.shape
    x0 = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc -= H_inv[i, j] * g[j]
        x0[i] = acc
    slack = np.empty(m)
    r = np.empty(m)
    inside = True
    for i in range(m):
        slack[i] = _TOL * (1.0 + abs(b[i]))
        acc = -b[i]
        for j in range(n):
            acc += A[i, j] * x0[j]
        r[i] = acc
        if not acc <= slack[i]:
            inside = False
    if inside:
        x[:] = x0
        return 0
    HA = np.zeros((n, m))
    for i in range(n):
        for t in range(m):
            acc = 0.0
            for j in range(n):
                acc += H_inv[i, j] * A[t, j]
            HA[i, t] = acc
    M = np.zeros((m, m))
    for i in range(m):
        for t in range(m):
            acc = 0.0
            for j in range(n):
                acc += A[i, j] * HA[j, t]
            M[i, t] = acc
    x_try = np.empty(n)
    lam_try = np.empty(n)
    # A guess needs only a nonzero determinant: the KKT conditions check it.
    if (
        0 < n_guess <= n
        and _candidate(H, g, A, b, x0, r, HA, M, slack, guess, n_guess, 0.0, x_try, lam_try)
        < np.inf
    ):
        x[:] = x_try
        for i in range(n_guess):
            active[i] = guess[i]
            lam[i] = max(lam_try[i], 0.0)
        return n_guess
    rows = np.empty(n, dtype=np.intp)
    for size in range(1, min(n, m) + 1):
        best = np.inf
        for i in range(size):
            rows[i] = i
        while True:
            threshold = _DEGENERATE
            for i in range(size):
                threshold *= abs(M[rows[i], rows[i]])
            value = _candidate(
                H, g, A, b, x0, r, HA, M, slack, rows, size, threshold, x_try, lam_try
            )
            if value < best:
                best = value
                x[:] = x_try
                for i in range(size):
                    active[i] = rows[i]
                    lam[i] = max(lam_try[i], 0.0)
            # The next combination in lexicographic order, as itertools.combinations.
            i = size - 1
            while i >= 0 and rows[i] == m - size + i:
                i -= 1
            if i < 0:
                break
            rows[i] += 1
            for j in range(i + 1, size):
                rows[j] = rows[j - 1] + 1
        if best < np.inf:
            return size
    return -1


@numba.njit(cache=True)
def law_kernel(
    H_inv: np.ndarray,
    A: np.ndarray,
    free: np.ndarray,
    rhs: np.ndarray,
    active: np.ndarray,
    size: int,
    out: np.ndarray,
) -> bool:
    """Compiled :func:`active_set_law` into out (n, c); False when ``M_W`` is singular."""
    n, c = free.shape
    out[:] = free
    if size == 0:
        return True
    HA = np.zeros((n, size))
    for i in range(n):
        for s in range(size):
            acc = 0.0
            for j in range(n):
                acc += H_inv[i, j] * A[active[s], j]
            HA[i, s] = acc
    Mw = np.zeros((size, size))
    R = np.zeros((size, c))
    for s in range(size):
        row = active[s]
        for t in range(size):
            acc = 0.0
            for j in range(n):
                acc += A[row, j] * HA[j, t]
            Mw[s, t] = acc
        for t in range(c):
            acc = -rhs[row, t]
            for j in range(n):
                acc += A[row, j] * free[j, t]
            R[s, t] = acc
    if _lu_solve(Mw, R) == 0.0:
        return False
    for i in range(n):
        for t in range(c):
            acc = 0.0
            for s in range(size):
                acc += HA[i, s] * R[s, t]
            out[i, t] -= acc
    return True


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
    f = np.ascontiguousarray
    n = H.shape[0]
    given = np.zeros(0, dtype=np.intp) if guess is None else f(guess, dtype=np.intp)
    x, active, lam = np.empty(n), np.empty(n, dtype=np.intp), np.empty(n)
    size = qp_kernel(
        f(H, dtype=float),
        f(H_inv, dtype=float),
        f(g, dtype=float),
        f(A, dtype=float),
        f(b, dtype=float),
        given,
        given.size,
        x,
        active,
        lam,
    )
    if size < 0:
        return None
    return SmallQpSolution(x, active[:size].copy(), lam[:size].copy())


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

    Raises:
        np.linalg.LinAlgError: The active rows are linearly dependent.
    """
    f = np.ascontiguousarray
    free = f(free, dtype=float)
    out = np.empty_like(free)
    rows = f(active, dtype=np.intp)
    if not law_kernel(
        f(H_inv, dtype=float), f(A, dtype=float), free, f(rhs, dtype=float), rows, rows.size, out
    ):
        raise np.linalg.LinAlgError("the active rows are linearly dependent.")
    return out

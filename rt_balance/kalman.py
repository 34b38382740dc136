"""Compiled Kalman-filter algebra shared by the EKF and the IMM (small dense matrices).

The filters' covariances are 6 x 6 for the paper's robot and the measurement
has four components: each NumPy call on matrices that small costs its call
overhead, not its arithmetic, and a filter step makes a few dozen of them.
These numba kernels do a prediction's or an update's algebra in one call each,
with the matrix products as loops (numba's BLAS calls on 6 x 6 cost more than
the arithmetic).

Notation as in :mod:`rt_balance.estimator`: ``y`` (ny,) the augmented state,
``P`` (ny, ny) its covariance, ``H`` (nz, ny) the measurement Jacobian, ``T``
(nz, nz) the measurement noise, ``e`` (nz,) the innovation, ``idx`` the
indices of the measurement components used (m of them).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "cholesky",
    "cholesky_into",
    "innovation_covariance",
    "innovation_covariance_into",
    "joseph_step_into",
    "joseph_update",
    "onto_interval",
    "picks",
    "picks_into",
    "predict_anchored_into",
]


@numba.njit(cache=True)
def predict_anchored_into(
    F: np.ndarray,
    P: np.ndarray,
    S: np.ndarray,
    y: np.ndarray,
    target: float,
    var: float,
    FP: np.ndarray,
    row: np.ndarray,
) -> None:
    """``P <- F P F' + S`` (eq. 16), then a scalar pseudo-measurement of ``y[-1]``, in place.

    ``F`` (k, ny) holds the first k rows of the transition; the other ny - k
    rows are the identity's (the random walks of the push and its location,
    and the other constant states), which the products skip. The
    pseudo-measurement ``y[-1] = target`` of variance ``var`` moves ``y``
    (ny,) in place; its Joseph form reduces exactly to ``P - P_r P_r' / (P_rr +
    var)`` with ``P_r`` the last row. ``FP`` (k, ny) and ``row`` (ny,) are
    the caller's scratch. (``F P`` is made before ``P`` is written, and the
    new upper triangle reads only ``FP`` and the old upper triangle, which
    the mirrored lower writes leave alone.)
    """
    k, ny = F.shape
    last = ny - 1
    for a in range(k):
        for b in range(ny):
            acc = 0.0
            for t in range(ny):
                acc += F[a, t] * P[t, b]
            FP[a, b] = acc
    for a in range(ny):
        for b in range(a, ny):  # symmetric: the upper triangle, mirrored
            if a >= k:
                acc = P[a, b]
            elif b >= k:
                acc = FP[a, b]
            else:
                acc = 0.0
                for t in range(ny):
                    acc += FP[a, t] * F[b, t]
            P[a, b] = acc + S[a, b]
            P[b, a] = P[a, b]
    s = P[last, last] + var
    gain = (target - y[last]) / s
    row[:] = P[last, :]
    for a in range(ny):
        y[a] += row[a] * gain
        for b in range(a, ny):
            P[a, b] -= row[a] * row[b] / s
            P[b, a] = P[a, b]


@numba.njit(cache=True)
def picks(H: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(m,) the component each row ``idx[k]`` of ``H`` (nz, ny) picks, or -1.

    A row that is a unit vector (an angle sensor's) picks its component: the
    products below read it instead of multiplying by the row (the same
    numbers for a finite P: the other terms are exact zeros; a non-finite
    entry elsewhere in P no longer spreads through them).
    """
    out = np.empty(idx.size, dtype=np.int64)
    picks_into(H, idx, out)
    return out


@numba.njit(cache=True)
def picks_into(H: np.ndarray, idx: np.ndarray, out: np.ndarray) -> None:
    """:func:`picks` into ``out`` (m,) int."""
    m, ny = idx.size, H.shape[1]
    out[:] = -1
    for k in range(m):
        row, ones, zeros = idx[k], -1, 0
        for b in range(ny):
            h = H[row, b]
            if h == 0.0:
                zeros += 1
            elif h == 1.0:
                ones = b
        if zeros == ny - 1 and ones >= 0:
            out[k] = ones


@numba.njit(cache=True)
def innovation_covariance(
    P: np.ndarray, H: np.ndarray, T: np.ndarray, idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``P H_u'`` (ny, m) and ``H_u P H_u' + T_uu`` (m, m), ``H_u`` the rows ``idx`` of H."""
    ny, m = P.shape[0], idx.size
    PHt, Sn = np.empty((ny, m)), np.empty((m, m))
    innovation_covariance_into(P, H, T, idx, picks(H, idx), PHt, Sn)
    return PHt, Sn


@numba.njit(cache=True)
def innovation_covariance_into(
    P: np.ndarray,
    H: np.ndarray,
    T: np.ndarray,
    idx: np.ndarray,
    pick: np.ndarray,
    PHt: np.ndarray,
    Sn: np.ndarray,
) -> None:
    """:func:`innovation_covariance` into ``PHt`` (ny, m) and ``Sn`` (m, m).

    ``pick``: the rows' picks, :func:`picks`.
    """
    ny, m = P.shape[0], idx.size
    for k in range(m):
        row, c = idx[k], pick[k]
        for a in range(ny):
            if c >= 0:
                PHt[a, k] = P[a, c]
            else:
                acc = 0.0
                for b in range(ny):
                    acc += P[a, b] * H[row, b]
                PHt[a, k] = acc
    for k in range(m):
        row, c = idx[k], pick[k]
        for col in range(m):
            if c >= 0:
                acc = PHt[c, col]
            else:
                acc = 0.0
                for a in range(ny):
                    acc += H[row, a] * PHt[a, col]
            Sn[k, col] = acc + T[row, idx[col]]


@numba.njit(cache=True)
def cholesky(A: np.ndarray) -> tuple[np.ndarray, bool]:
    """Lower Cholesky factor of a small symmetric matrix; False if not positive definite."""
    L = np.empty_like(A)
    return L, cholesky_into(A, L)


@numba.njit(cache=True)
def cholesky_into(A: np.ndarray, L: np.ndarray) -> bool:
    """:func:`cholesky` of ``A`` (m, m) into ``L`` (m, m); False if not positive definite."""
    m = A.shape[0]
    L[:] = 0.0
    for k in range(m):
        for col in range(k + 1):
            acc = A[k, col]
            for t in range(col):
                acc -= L[k, t] * L[col, t]
            if col == k:
                if not acc > 0.0:
                    return False
                L[k, k] = math.sqrt(acc)
            else:
                L[k, col] = acc / L[col, col]
    return True


@numba.njit(cache=True)
def joseph_update(
    y: np.ndarray, P: np.ndarray, H: np.ndarray, T: np.ndarray, e: np.ndarray, idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Eqs. (17)-(20) on the components ``idx``: ``(y+, P+, NIS, log det S)``.

    :func:`joseph_step_into` after :func:`innovation_covariance` and its
    :func:`cholesky`, with scratch of its own. ``y`` and ``P`` are left as they
    are; the NIS is ``nan`` when ``S`` is not positive definite.
    """
    PHt, Sn = innovation_covariance(P, H, T, idx)
    L, ok = cholesky(Sn)
    y_new, P_new = y.copy(), P.copy()
    if not ok:
        return y_new, P_new, math.nan, math.nan
    ny, m = y.shape[0], idx.size
    work = (picks(H, idx), np.empty((m, ny + 1)), np.empty((ny, ny)), np.empty((ny, m)))
    nis, logdet = joseph_step_into(y_new, P_new, H, T, e, idx, PHt, L, work)
    return y_new, P_new, nis, logdet


@numba.njit(cache=True)
def joseph_step_into(
    y: np.ndarray,
    P: np.ndarray,
    H: np.ndarray,
    T: np.ndarray,
    e: np.ndarray,
    idx: np.ndarray,
    PHt: np.ndarray,
    L: np.ndarray,
    work: tuple,
) -> tuple[float, float]:
    """Eqs. (17)-(20) in place on ``y`` (ny,) and ``P`` (ny, ny), from ``P H_u'`` and ``L``.

    ``P H_u'`` (ny, m, a separate array) and the Cholesky factor ``L`` of
    ``S = H_u P H_u' + T_uu`` from this ``P``, as :func:`innovation_covariance`
    and :func:`cholesky` make them:
    ``K = P H_u' S^-1``, ``y+ = y + K e_u`` and the Joseph form ``P+ = (I -
    K H_u) P (I - K H_u)' + K T_uu K'``, made exactly symmetric. Returns the
    NIS ``e_u' S^-1 e_u`` and ``log det S``.

    The products are grouped for the small sizes: ``A P = P - K (P H_u')'``
    (``H_u P`` is ``(P H_u')'``), then ``P+ = A P + (K T_uu - A P H_u') K'`` on
    the upper triangle, mirrored (rows of ``H`` that pick a component, as
    :func:`picks`, read it). With the optimal ``K`` the bracket vanishes in
    exact arithmetic; computed, it is the Joseph form's correction of the
    rounding that keeps ``P+`` positive definite.

    ``work``, the caller's scratch (a bank of filters allocates it once): H's
    picks (m,) int (:func:`picks`), then ``K'`` beside ``S^-1 e_u`` (m, ny +
    1), ``(I - K H_u) P`` (ny, ny) and the bracket (ny, m).
    """
    ny, m = y.shape[0], idx.size
    pick, Kt, AP, M = work
    for col in range(ny + 1):  # Kt = S^-1 [P H_u' | e_u]': K' and S^-1 e_u
        for k in range(m):
            acc = PHt[col, k] if col < ny else e[idx[k]]
            for t in range(k):
                acc -= L[k, t] * Kt[t, col]
            Kt[k, col] = acc / L[k, k]
        for k in range(m - 1, -1, -1):
            acc = Kt[k, col]
            for t in range(k + 1, m):
                acc -= L[t, k] * Kt[t, col]
            Kt[k, col] = acc / L[k, k]
    nis, logdet = 0.0, 0.0
    for k in range(m):
        nis += e[idx[k]] * Kt[k, ny]
        logdet += math.log(L[k, k])
    for a in range(ny):
        acc = y[a]
        for k in range(m):
            acc += PHt[a, k] * Kt[k, ny]
        y[a] = acc
    # AP: (I - K H_u) P
    for a in range(ny):
        for b in range(ny):
            acc = P[a, b]
            for k in range(m):
                acc -= Kt[k, a] * PHt[b, k]
            AP[a, b] = acc
    # M: K T_uu - A P H_u'
    for a in range(ny):
        for k in range(m):
            acc = 0.0
            for t in range(m):
                acc += Kt[t, a] * T[idx[t], idx[k]]
            row, c = idx[k], pick[k]
            if c >= 0:
                acc -= AP[a, c]
            else:
                for t in range(ny):
                    acc -= AP[a, t] * H[row, t]
            M[a, k] = acc
    for a in range(ny):
        for b in range(a, ny):
            acc = AP[a, b]
            for k in range(m):
                acc += M[a, k] * Kt[k, b]
            P[a, b] = acc
            P[b, a] = acc
    return nis, 2.0 * logdet


@numba.njit(cache=True)
def onto_interval(y: np.ndarray, P: np.ndarray, lo: float, hi: float) -> None:
    """``y[-1]`` onto ``[lo, hi]`` along the covariance P (ny, ny), in place on y (ny,).

    The estimate projection of constrained Kalman filtering: the other
    components move with the last as far as they are correlated with it,
    which a bare clamp would leave inconsistent.
    """
    last = y.shape[0] - 1
    value = y[last]
    bound = min(max(value, lo), hi)
    if value != bound:
        if P[last, last] > 0.0:
            shift = (value - bound) / P[last, last]
            for a in range(last + 1):
                y[a] -= P[a, last] * shift
        y[last] = bound

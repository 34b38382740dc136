"""The filters' compiled Kalman algebra against the textbook formulas in NumPy."""

import numpy as np
import pytest

from rt_balance.kalman import (
    cholesky,
    innovation_covariance,
    joseph_update,
    picks,
    predict_anchored_into,
)


def spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T + 0.1 * np.eye(n)


@pytest.mark.parametrize("sensors", [False, True])
@pytest.mark.parametrize("idx", [[0, 1, 2, 3], [0, 2, 3], [3]])
def test_joseph_update_is_the_textbook_joseph_form(idx, sensors):
    """``K = P H' S^-1``, ``y + K e``, ``(I - K H) P (I - K H)' + K T K'``, the NIS and log det S.

    On a subset of the components (the others dropped) and a measurement noise
    with correlated rows; the result exactly symmetric. With ``sensors`` the
    first two rows of H pick a component each, as the angle sensors' do
    (:func:`rt_balance.kalman.picks`).
    """
    rng = np.random.default_rng(len(idx))
    ny, nz = 7, 4
    P, T = spd(rng, ny), spd(rng, nz)
    H, y, e = rng.standard_normal((nz, ny)), rng.standard_normal(ny), rng.standard_normal(nz)
    if sensors:
        H[:2] = np.eye(ny)[[0, 1]]
        assert picks(H, np.array(idx)).tolist() == [k if k < 2 else -1 for k in idx]
    y_new, P_new, nis, logdet = joseph_update(y, P, H, T, e, np.array(idx))
    Hu, Tu, eu = H[idx], T[np.ix_(idx, idx)], e[idx]
    S = Hu @ P @ Hu.T + Tu
    K = P @ Hu.T @ np.linalg.inv(S)
    A = np.eye(ny) - K @ Hu
    np.testing.assert_allclose(y_new, y + K @ eu, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P_new, A @ P @ A.T + K @ Tu @ K.T, rtol=1e-10, atol=1e-12)
    assert np.array_equal(P_new, P_new.T)
    assert nis == pytest.approx(eu @ np.linalg.solve(S, eu), rel=1e-12)
    assert logdet == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-12)


def test_joseph_update_reports_a_singular_innovation_covariance():
    """S not positive definite: NaN NIS, the estimate and covariance unchanged."""
    ny = 3
    P, H, T = np.eye(ny), np.eye(ny), -2.0 * np.eye(ny)
    y = np.ones(ny)
    y_new, P_new, nis, _ = joseph_update(y, P, H, T, np.ones(ny), np.arange(ny))
    assert np.isnan(nis) and np.array_equal(y_new, y) and np.array_equal(P_new, P)
    assert not cholesky(innovation_covariance(P, H, T, np.arange(ny))[1])[1]


def test_predict_anchored_is_eq_16_then_the_scalar_anchor():
    """``F P F' + S`` (F's last rows the identity's), then the anchor ``y[-1] = target``."""
    rng = np.random.default_rng(5)
    ny, k = 7, 4  # the first k rows of F given, the others the identity's
    F, P, S = np.eye(ny), spd(rng, ny), spd(rng, ny)
    F[:k] = rng.standard_normal((k, ny))
    y = rng.standard_normal(ny)
    target, var = 0.4, 0.02
    moved, P_new = y.copy(), P.copy()
    predict_anchored_into(F[:k], P_new, S, moved, target, var, np.empty((k, ny)), np.empty(ny))
    Pp = F @ P @ F.T + S
    k = Pp[:, -1] / (Pp[-1, -1] + var)
    np.testing.assert_allclose(moved, y + k * (target - y[-1]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P_new, Pp - np.outer(k, Pp[-1]), rtol=1e-10, atol=1e-12)
    assert np.array_equal(P_new, P_new.T)

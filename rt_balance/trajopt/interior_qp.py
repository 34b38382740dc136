"""A primal-dual interior-point method for the SQP's banded QP subproblem.

Notation (n variables, m_e equality rows, m_i inequality rows, all sparse)::

    minimise    z'H z / 2 + g'z
    subject to  E z = e                    (m_e,)  the linearised dynamics, eq. (2)
                lo <= z <= hi              (n,)    torque box and state box
                F z <= d                   (m_i,)  the linearised foot rows

Mehrotra's predictor-corrector on the slack form ``G z + s = h``, ``s, lam >= 0``
with ``G = [I; -I; F]``. Each Newton step solves the reduced KKT system

    [ H + G' Sigma G + delta I     E'       ] [dz]   [r_1]
    [ E                          -delta I   ] [dy] = [r_2],     Sigma = lam / s

whose matrix, with the variables and the equality rows interleaved knot by knot
(the caller's ordering), is banded: the multiple-shooting structure couples only
neighbouring knots. LAPACK's banded LU (``dgbtrf``/``dgbtrs``) factors it in
O(n b^2) for half bandwidth b, a millisecond at 300 knots, where a general
sparse solver spends tens. The sparsity pattern is fixed, so every index into
the band is computed once.

The method stops at a tolerance relative to the problem's scale. When it fails
to converge it judges infeasibility only by proof: on an infeasible QP the
multipliers grow without bound along a Farkas direction, and the last ones are
checked as a certificate (:meth:`InteriorPointQp._certified_infeasible`). Without
one the caller falls back to a solver that judges the rest (proxsuite in
:mod:`rt_balance.trajopt.transcription`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dgbtrf, dgbtrs

__all__ = ["InteriorPointQp", "IpmResult"]

_STEP_TO_BOUNDARY = 0.995
"""Fraction of the step to the boundary of s, lam >= 0 taken."""
_DELTA = 1e-10
"""Primal and dual regularisation of the KKT matrix."""
_DIVERGED = 1e9
"""An iterate or multiplier beyond this magnitude: the QP is (nearly) infeasible. The
SQP's QPs have multipliers up to about 1e5 (at the 42 N head push); on infeasible
ones they grow without bound, past 1e8 within some 15 iterations."""


@dataclass(frozen=True)
class IpmResult:
    """Outcome of one solve.

    Attributes:
        converged: Whether the tolerances were met.
        x: (n,) primal solution. y: (m_e,) equality multipliers.
        lam: (2 n + m_i,) inequality multipliers (upper box, lower box, F rows).
        iterations: Newton iterations taken.
        infeasible: Not converged, and the last multipliers prove the QP
            infeasible (a Farkas certificate, checked with a margin for rounding).
    """

    converged: bool
    x: np.ndarray
    y: np.ndarray
    lam: np.ndarray
    iterations: int
    infeasible: bool = False


class InteriorPointQp:
    """The QP's fixed structure: sparsity patterns, the band and its index maps.

    Args:
        n: Number of variables.
        h_rows, h_cols: Entries of H (upper and lower triangle both).
        e_rows, e_cols: Entries of E (m_e rows).
        f_rows, f_cols: Entries of F (m_i rows).
        var_order: (n,) position of each variable in the KKT system.
        eq_order: (m_e,) position of each equality row's multiplier in it.
    """

    def __init__(
        self,
        n: int,
        h_rows: np.ndarray,
        h_cols: np.ndarray,
        e_rows: np.ndarray,
        e_cols: np.ndarray,
        f_rows: np.ndarray,
        f_cols: np.ndarray,
        var_order: np.ndarray,
        eq_order: np.ndarray,
    ) -> None:
        self.n = n
        self.m_e = int(eq_order.size)
        self.m_i = int(f_rows.max()) + 1 if f_rows.size else 0
        self.size = n + self.m_e
        self.e_rows, self.e_cols = e_rows, e_cols
        self.f_rows, self.f_cols = f_rows, f_cols
        self.h_rows, self.h_cols = h_rows, h_cols
        # Pairs of F entries in the same row: their products fill F' Sigma F.
        order = np.argsort(f_rows, kind="stable")
        counts = np.bincount(f_rows, minlength=self.m_i)
        starts = np.concatenate(([0], np.cumsum(counts)))
        pair_a, pair_b = [], []
        for row in range(self.m_i):
            entries = order[starts[row] : starts[row + 1]]
            pair_a.append(np.repeat(entries, entries.size))
            pair_b.append(np.tile(entries, entries.size))
        self.pair_a = np.concatenate(pair_a) if pair_a else np.zeros(0, dtype=np.intp)
        self.pair_b = np.concatenate(pair_b) if pair_b else np.zeros(0, dtype=np.intp)
        diag = np.arange(n)
        # Every KKT entry as (position row, position column).
        rows = np.concatenate(
            (
                var_order[h_rows],
                var_order[diag],
                var_order[f_cols[self.pair_a]],
                eq_order[e_rows],
                var_order[e_cols],
                eq_order,
            )
        )
        cols = np.concatenate(
            (
                var_order[h_cols],
                var_order[diag],
                var_order[f_cols[self.pair_b]],
                var_order[e_cols],
                eq_order[e_rows],
                eq_order,
            )
        )
        self.kl = self.ku = int(np.abs(rows - cols).max())
        self.band_rows = 2 * self.kl + self.ku + 1
        self.flat = (self.kl + self.ku + rows - cols) * self.size + cols
        self.n_h = h_rows.size
        self.n_pairs = self.pair_a.size
        self.var_order = var_order
        self.eq_order = eq_order

    # ------------------------------------------------------------------ algebra

    def _kkt(
        self, h_vals: np.ndarray, box: np.ndarray, pair_vals: np.ndarray, e_vals: np.ndarray
    ) -> np.ndarray:
        """The band (2 kl + ku + 1, size) of the reduced KKT matrix."""
        weights = np.concatenate(
            (h_vals, box + _DELTA, pair_vals, e_vals, e_vals, np.full(self.m_e, -_DELTA))
        )
        band = np.bincount(self.flat, weights, minlength=self.band_rows * self.size)
        return band.reshape(self.band_rows, self.size)

    def solve(
        self,
        h_vals: np.ndarray,
        g: np.ndarray,
        e_vals: np.ndarray,
        e: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        f_vals: np.ndarray,
        d: np.ndarray,
        x0: np.ndarray,
        *,
        tol: float = 1e-9,
        dual_tol: float = 1e-9,
        max_iter: int = 50,
    ) -> IpmResult:
        """Solve the QP from the primal guess x0 (clipped into the box).

        Args:
            h_vals, e_vals, f_vals: Values of the entries of H, E, F.
            g: (n,) linear cost. e: (m_e,). lo, hi: (n,) finite bounds. d: (m_i,).
            x0: (n,) starting point.
            tol: Tolerance on the primal residuals [the rows' units].
            dual_tol: Tolerance on the dual residual and the duality measure,
                relative to the gradients' scale (the multipliers reach 1e5 here).
            max_iter: Newton iterations before giving up.
        """
        n = self.n
        ops = _Operators(self, h_vals, e_vals, f_vals)
        h = np.concatenate((hi, -lo, d))
        width = hi - lo
        x = np.clip(x0, lo + 0.01 * width, hi - 0.01 * width)
        y = np.zeros(self.m_e)
        s = np.maximum(h - ops.G(x), 1e-2 * (1.0 + np.abs(h)))
        lam = np.ones_like(s)
        scale_g = 1.0 + float(np.abs(g).max())
        pair_f = f_vals[self.pair_a] * f_vals[self.pair_b]
        pair_rows = 2 * n + self.f_rows[self.pair_a]
        n_ineq = s.size
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            for it in range(1, max_iter + 1):
                Hx, Gtl, Ety = ops.H(x), ops.Gt(lam), ops.Et(y)
                res = _Residuals(Hx + g + Ety + Gtl, ops.E(x) - e, ops.G(x) + s - h)
                mu = float(s @ lam) / n_ineq
                dual_scale = scale_g + max(
                    float(np.abs(Hx).max()), float(np.abs(Ety).max()), float(np.abs(Gtl).max())
                )
                centred = mu <= dual_tol * dual_scale
                if (
                    centred
                    and float(np.abs(res.dual).max()) <= dual_tol * dual_scale
                    and float(np.abs(res.eq).max()) <= tol
                    and float(np.abs(res.ineq).max()) <= tol
                ):
                    return IpmResult(True, x, y, lam, it - 1)
                sigma_w = lam / s
                box = sigma_w[:n] + sigma_w[n : 2 * n]
                band = self._kkt(h_vals, box, pair_f * sigma_w[pair_rows], e_vals)
                lu, piv, info = dgbtrf(band, self.kl, self.ku, overwrite_ab=1)
                if info != 0:
                    break
                factor = (lu, piv)
                dx, dy, ds, dlam = self._newton(ops, factor, res, s * lam, s, lam)
                a_p, a_d = _step(s, ds), _step(lam, dlam)
                mu_aff = float((s + a_p * ds) @ (lam + a_d * dlam)) / n_ineq
                # Once complementarity is met, hold it while the residuals catch up:
                # driving it on to zero only makes Sigma, and the KKT matrix, singular.
                sigma = 1.0 if centred else (mu_aff / mu) ** 3
                r_c = s * lam + ds * dlam - sigma * mu
                dx, dy, ds, dlam = self._newton(ops, factor, res, r_c, s, lam)
                a_p = min(1.0, _STEP_TO_BOUNDARY * _step(s, ds, 1.0 / _STEP_TO_BOUNDARY))
                a_d = min(1.0, _STEP_TO_BOUNDARY * _step(lam, dlam, 1.0 / _STEP_TO_BOUNDARY))
                x = x + a_p * dx
                s = s + a_p * ds
                y = y + a_d * dy
                lam = lam + a_d * dlam
                if not (np.abs(x).max() < _DIVERGED and np.abs(lam).max() < _DIVERGED):
                    break
        infeasible = self._certified_infeasible(ops, y, lam[2 * n :], e, lo, hi, d)
        return IpmResult(False, x, y, lam, it, infeasible)

    def _certified_infeasible(
        self,
        ops: _Operators,
        y: np.ndarray,
        lam_f: np.ndarray,
        e: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        d: np.ndarray,
    ) -> bool:
        """Whether (y, lam_f) prove that no z meets the rows (Farkas' lemma).

        For every z in the box with ``E z = e`` and ``F z <= d``, and every y and
        ``lam_f >= 0``: ``r'z <= e'y + d'lam_f`` with ``r = E'y + F'lam_f``. Over
        the box ``r'z`` is at least ``sum_i min(r_i lo_i, r_i hi_i)``; when that
        bound exceeds ``e'y + d'lam_f`` no such z exists. The margin covers the
        rounding of every sum (1e-9 of their absolute terms, against about 1e-12).

        Args:
            ops: The QP's operators. y: (m_e,) and lam_f: (m_i,) multipliers (the
                interior point's, lam_f > 0). e: (m_e,). lo, hi: (n,). d: (m_i,).
        """
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(lam_f))):
            return False
        r = ops.Et(y) + ops.Ft(lam_f)
        r_abs = ops.Et(np.abs(y), absolute=True) + ops.Ft(lam_f, absolute=True)
        bound = np.minimum(r * lo, r * hi).sum()
        value = e @ y + d @ lam_f
        size = np.abs(e * y).sum() + np.abs(d * lam_f).sum()
        margin = 1e-9 * (size + r_abs @ np.maximum(np.abs(lo), np.abs(hi)))
        return bool(bound - value > margin)

    def _newton(
        self,
        ops: _Operators,
        factor: tuple[np.ndarray, np.ndarray],
        res: _Residuals,
        r_c: np.ndarray,
        s: np.ndarray,
        lam: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One Newton direction (dx, dy, ds, dlam) for complementarity target ``s lam = r_c``."""
        rhs = np.empty(self.size)
        rhs[self.var_order] = -res.dual - ops.Gt((lam * res.ineq - r_c) / s)
        rhs[self.eq_order] = -res.eq
        sol, _ = dgbtrs(factor[0], self.kl, self.ku, rhs, factor[1])
        dx, dy = sol[self.var_order], sol[self.eq_order]
        ds = -res.ineq - ops.G(dx)
        dlam = (-r_c - lam * ds) / s
        return dx, dy, ds, dlam


@dataclass(frozen=True)
class _Residuals:
    """KKT residuals: dual (n,), equality (m_e,), inequality with slack (2 n + m_i,)."""

    dual: np.ndarray
    eq: np.ndarray
    ineq: np.ndarray


class _Operators:
    """Products with H, E, E', G = [I; -I; F] and G' for one set of values."""

    def __init__(
        self, qp: InteriorPointQp, h_vals: np.ndarray, e_vals: np.ndarray, f_vals: np.ndarray
    ) -> None:
        self.qp, self.h_vals, self.e_vals, self.f_vals = qp, h_vals, e_vals, f_vals

    def H(self, v: np.ndarray) -> np.ndarray:
        qp = self.qp
        return np.bincount(qp.h_rows, self.h_vals * v[qp.h_cols], minlength=qp.n)

    def E(self, v: np.ndarray) -> np.ndarray:
        qp = self.qp
        return np.bincount(qp.e_rows, self.e_vals * v[qp.e_cols], minlength=qp.m_e)

    def Et(self, w: np.ndarray, absolute: bool = False) -> np.ndarray:
        qp = self.qp
        vals = np.abs(self.e_vals) if absolute else self.e_vals
        return np.bincount(qp.e_cols, vals * w[qp.e_rows], minlength=qp.n)

    def Ft(self, w: np.ndarray, absolute: bool = False) -> np.ndarray:
        """F' w for w (m_i,); with ``absolute``, |F|' w."""
        qp = self.qp
        vals = np.abs(self.f_vals) if absolute else self.f_vals
        return np.bincount(qp.f_cols, vals * w[qp.f_rows], minlength=qp.n)

    def G(self, v: np.ndarray) -> np.ndarray:
        qp = self.qp
        Fv = np.bincount(qp.f_rows, self.f_vals * v[qp.f_cols], minlength=qp.m_i)
        return np.concatenate((v, -v, Fv))

    def Gt(self, w: np.ndarray) -> np.ndarray:
        qp = self.qp
        n = qp.n
        return w[:n] - w[n : 2 * n] + self.Ft(w[2 * n :])


def _step(v: np.ndarray, dv: np.ndarray, cap: float = 1.0) -> float:
    """Largest alpha <= cap with ``v + alpha dv >= 0``."""
    neg = dv < 0.0
    if not neg.any():
        return cap
    return min(cap, float((-v[neg] / dv[neg]).min()))

"""The identification Jacobian of an ensemble as what it is: an arrow.

Every residual row of a fit depends on the shared parameters θ and on at most one
shift's own variables (its free q0 entries and gain): a shift's data rows, its gain-prior
and R0 rows touch only its own columns; the stability and R̄ rows touch θ alone.  Stored
densely, the Jacobian of E shifts has E·K·m rows and p + E·c columns, and the
Gauss-Newton normal matrix costs E·K·m·(p + E·c)² - quadratic in E in memory and cubic in
time (Combined, 150 plant shifts: 1.9 GB, 3.5-4.9 s per iteration; 1000 shifts would need
~70 GB).  Kept as blocks and solved by the Schur complement of the per-shift blocks, both
are linear in E.

:class:`ArrowJacobian` holds the blocks and acts as the matrix does where the optimizer
uses it (``J @ v``, ``J.T @ r``); :meth:`ArrowJacobian.normal` gives the normal matrix
JᵀJ as blocks, whose :meth:`ArrowNormal.solve` solves the damped Levenberg-Marquardt
system (JᵀJ + μ·diag(d)) x = b exactly (to rounding; tested against the dense solve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RowGroup:
    """Rows that every shift has the same number of (e.g. its K·m data rows).

    rows (E, R): their positions in the residual vector; T (E, R, p) their θ part;
    Q (E, R, c) their part in the shift's own c columns (None: zero)."""

    rows: np.ndarray
    T: np.ndarray | None
    Q: np.ndarray | None


class ArrowJacobian:
    """J with per-shift row groups and shared rows; columns [θ (p), shift 0's c, …].

    groups: :class:`RowGroup` list; shared_rows (R_s,) and G (R_s, p): rows of θ alone
    (R_s may be 0); n_rows: the residual vector's length.
    """

    def __init__(self, groups, shared_rows, G, n_rows: int, p: int, E: int, c: int):
        self.groups, self.shared_rows = list(groups), np.asarray(shared_rows, int)
        self.G = np.asarray(G, float).reshape(-1, int(p))
        self.p, self.E, self.c = int(p), int(E), int(c)
        self.shape = (int(n_rows), self.p + self.E * self.c)

    @property
    def T(self):
        return _Transposed(self)

    def __array__(self, dtype=None, copy=None):  # np.asarray(J): the dense matrix
        a = self.toarray()
        return a if dtype is None else a.astype(dtype)

    def __matmul__(self, v):
        v = np.asarray(v, float)
        vt, vq = v[: self.p], v[self.p:].reshape(self.E, self.c)
        out = np.zeros(self.shape[0])
        for g in self.groups:
            y = np.zeros(g.rows.shape)
            if g.T is not None:
                y += g.T @ vt
            if g.Q is not None:
                y += np.matmul(g.Q, vq[..., None])[..., 0]
            out[g.rows] = y
        out[self.shared_rows] = self.G @ vt
        return out

    def rmatvec(self, r):
        """Jᵀ r."""
        r = np.asarray(r, float)
        gt = np.zeros(self.p)
        gq = np.zeros((self.E, self.c))
        for g in self.groups:
            re = r[g.rows]
            if g.T is not None:
                gt += g.T.reshape(-1, self.p).T @ re.reshape(-1)
            if g.Q is not None:
                gq += np.matmul(re[:, None, :], g.Q)[:, 0]
        gt += self.G.T @ r[self.shared_rows]
        return np.concatenate([gt, gq.reshape(-1)])

    def normal(self) -> ArrowNormal:
        """JᵀJ as blocks: θθ (p, p), θq (E, p, c), qq (E, c, c)."""
        p, E, c = self.p, self.E, self.c
        Htt = np.zeros((p, p))
        Htq = np.zeros((E, p, c))
        Hqq = np.zeros((E, c, c))
        for g in self.groups:
            if g.T is not None:
                T2 = g.T.reshape(-1, p)
                Htt += T2.T @ T2
            if g.Q is not None:
                Qt = np.swapaxes(g.Q, 1, 2)
                Hqq += Qt @ g.Q
                if g.T is not None:
                    Htq += np.swapaxes(g.T, 1, 2) @ g.Q
        Htt += self.G.T @ self.G
        return ArrowNormal(Htt, Htq, Hqq)

    def toarray(self) -> np.ndarray:
        """The dense matrix (tests, small problems)."""
        out = np.zeros(self.shape)
        cols = self.p + np.arange(self.E * self.c).reshape(self.E, self.c)
        for g in self.groups:
            for e in range(self.E):
                if g.T is not None:
                    out[g.rows[e], : self.p] = g.T[e]
                if g.Q is not None:
                    out[np.ix_(g.rows[e], cols[e])] = g.Q[e]
        out[self.shared_rows, : self.p] = self.G
        return out


class _Transposed:
    def __init__(self, J):
        self.J = J

    def __matmul__(self, r):
        return self.J.rmatvec(r)


@dataclass
class ArrowNormal:
    """JᵀJ of an :class:`ArrowJacobian` as blocks."""

    Htt: np.ndarray
    Htq: np.ndarray
    Hqq: np.ndarray

    def diag(self) -> np.ndarray:
        return np.concatenate([np.diag(self.Htt),
                               np.diagonal(self.Hqq, axis1=1, axis2=2).reshape(-1)])

    def solve(self, mu: float, d, b) -> np.ndarray:
        """x of (JᵀJ + μ·diag(d)) x = b: each shift's block eliminated (Schur complement),
        the p × p system in θ solved, the shifts' parts back-substituted.  Raises
        ``numpy.linalg.LinAlgError`` for a singular system, as ``numpy.linalg.solve``."""
        p = self.Htt.shape[0]
        E, c = self.Hqq.shape[0], self.Hqq.shape[1]
        d, b = np.asarray(d, float), np.asarray(b, float)
        bt, bq = b[:p], b[p:].reshape(E, c)
        A = self.Htt + mu * np.diag(d[:p])
        if c == 0:
            return np.linalg.solve(A, bt)
        Aq = self.Hqq + mu * (np.eye(c) * d[p:].reshape(E, 1, c))  # (E, c, c) + diagonal
        # per shift: Aq⁻¹ [Hqt | bq]
        rhs = np.concatenate([np.swapaxes(self.Htq, 1, 2), bq[..., None]], axis=2)
        X = np.linalg.solve(Aq, rhs)  # (E, c, p + 1)
        Hs = np.swapaxes(self.Htq, 0, 1).reshape(p, E * c)  # [Hθq_0 … Hθq_E-1]
        S = A - Hs @ X[..., :p].reshape(E * c, p)
        st = bt - Hs @ X[..., p].reshape(E * c)
        xt = np.linalg.solve(S, st)
        xq = X[..., p] - X[..., :p] @ xt
        return np.concatenate([xt, xq.reshape(-1)])


class DenseNormal:
    """JᵀJ of a dense Jacobian (the solve as it always was: one ``numpy.linalg.solve``)."""

    def __init__(self, J):
        self.H = J.T @ J

    def diag(self) -> np.ndarray:
        return np.diag(self.H)

    def solve(self, mu: float, d, b) -> np.ndarray:
        return np.linalg.solve(self.H + mu * np.diag(d), b)


def normal_matrix(J):
    """JᵀJ of a dense Jacobian or an :class:`ArrowJacobian`, with ``diag()`` and
    ``solve(μ, d, b)``."""
    return J.normal() if isinstance(J, ArrowJacobian) else DenseNormal(J)

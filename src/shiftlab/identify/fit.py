"""Fit an :class:`IdentificationProblem`: start, optimize, validate, quantify uncertainty."""

from __future__ import annotations

import time
import warnings

import numpy as np

from shiftlab.data.segment import command_hint
from shiftlab.device import cancel_on_error
from shiftlab.errors import ConfigError
from shiftlab.identify.metrics import channel_metrics, fit_text
from shiftlab.identify.optimizers import (
    GaussNewton,
    OptimizeResult,
    Status,
    make_optimizer,
    resolve_geodesic,
)
from shiftlab.identify.problem import (
    IdentificationProblem,
    output_jacobian,
    precompile_fit,
    sensitivities,
)
from shiftlab.identify.result import FitResult

Q0_SCALE = 0.05  # normalized-state scale of the q0 variables (5 % of full scale)
#: from this many shifts on, Gauss-Newton keeps the Jacobian as an arrow (per-shift q0
#: blocks, Schur-complement solve; identify.arrow) instead of a dense matrix
ARROW_MIN_SHIFTS = 20


def theta_scale(theta) -> np.ndarray:
    """Per-parameter scale s_θ = max(|θ|, 5 % of the median nonzero |θ|) (1 if all 0):
    the optimization variables θ/s_θ, the scalar R̄ prior's relative deviation, the
    covariance's column scaling."""
    a = np.abs(np.asarray(theta, float))
    floor = 0.05 * np.median(a[a > 0]) if np.any(a > 0) else 1.0
    return np.maximum(a, floor)


class Variables:
    """Map between normalized optimization variables z and (θ, q0).

    z = [θ_free / s_θ, (q0_free − q0_start) / s_q]; s_θ = max(|θ0|, 5 % of median |θ0|).
    """

    def __init__(self, problem: IdentificationProblem, theta0, q0_start, cost):
        self.problem, self.cost = problem, cost
        self.theta0 = np.asarray(theta0, float).copy()
        self.q0s = np.asarray(q0_start, float).copy()
        self.fi = np.flatnonzero(problem.free)
        self.s_theta = theta_scale(self.theta0)
        self.qmask = problem.q0_mask.copy()
        self.nq = int(self.qmask.sum())
        # per-shift gains (nuisance): log-prior on their q0 entries (if estimated)
        gm = np.zeros_like(self.qmask)
        gm[:, problem.gain_idx] = True
        self.gmask = gm & self.qmask
        self._gpos = np.flatnonzero(self.gmask[self.qmask])  # positions in zq
        self._gc = (problem.nuisance_weight / problem.n_experiments
                    / problem.nuisance_sigma ** 2)
        #: Routh-Hurwitz penalty on θ (None when the problem's stability is off)
        self.stability = problem.stability_penalty()
        # factors L Lᵀ of the cost's weights, once (the residuals use them every step)
        d = cost.data
        self._Lq = psd_factor(d.Q)
        self._sw = np.sqrt(np.asarray(d.w))[None, :, None]  # √ quadrature weights (1, K, 1)
        self._Lbar = psd_factor(d.Rbar) if np.any(np.asarray(d.Rbar)) else None
        self._L0 = psd_factor(d.R0) if np.any(np.asarray(d.R0)) else None
        #: q0 entries set from θ (estimate_q0="rule": the unmeasured ones by the
        #: first-sample rule; nuisance_fit="pre_window": the gains)
        self.follow_idx = problem.follow_idx
        problem.check_pre_window()
        self.follows = bool(self.follow_idx)
        self._followed_at = None  # (θ, values, ∂/∂θ) of the last θ
        #: the residuals' Jacobian as an arrow (identify.arrow): ensembles of at least
        #: ARROW_MIN_SHIFTS shifts with the same number of free q0 entries each
        counts = self.qmask.sum(axis=1)
        self.arrow = bool(problem.n_experiments >= ARROW_MIN_SHIFTS and counts[0] > 0
                          and not problem.gains_follow and np.all(counts == counts[0])
                          and np.all(self.gmask.sum(axis=1) == self.gmask[0].sum()))
        if self.arrow:  # each shift's free entries: their states, in z's order
            self._qcols = np.array([np.flatnonzero(m) for m in self.qmask])

    def gain_prior_rows(self, theta, q0, jacobian: bool = True):
        """The gain prior ½·c·Σ (log g)² as residual rows √c·log g over every gain the
        fit sets - estimated (joint) or following θ (nuisance_fit="pre_window") - and
        their Jacobian wrt z (E·n_g or 0 rows; None with ``jacobian=False``).  It anchors
        the gains' geometric mean at 1 (θ's engine-torque scale trades against every gain
        at once)."""
        p, q0 = self.problem, np.asarray(q0, float)
        sc = np.sqrt(self._gc)
        if p.gains_follow:
            g = q0[:, p.gain_idx].reshape(-1)
        elif self._gpos.size:
            g = q0[self.gmask]
        else:
            return np.zeros(0), (np.zeros((0, self.size)) if jacobian else None)
        rows = sc * np.log(np.maximum(g, 1e-300))
        if not jacobian:
            return rows, None
        Jz = np.zeros((g.size, self.size))
        if p.gains_follow:  # g(θ): through the calibration's derivative
            dg = self.followed(theta)[1][:, -len(p.gain_idx):, :].reshape(g.size, -1)
            Jz[:, : self.fi.size] = (sc / g)[:, None] * dg[:, self.fi] * self.s_theta[self.fi]
        else:  # estimated: their own z entries
            Jz[np.arange(g.size), self.fi.size + self._gpos] = sc / g * Q0_SCALE
        return rows, Jz

    @property
    def size(self) -> int:
        return self.fi.size + self.nq

    def pack(self, theta, q0) -> np.ndarray:
        zt = np.asarray(theta, float)[self.fi] / self.s_theta[self.fi]
        zq = ((np.asarray(q0, float) - self.q0s) / Q0_SCALE)[self.qmask]
        return np.concatenate([zt, zq])

    def unpack(self, z, derivatives: bool = True):
        """(θ, q0) of z; ``derivatives=False``: the followed entries' values without
        their derivative (a point whose Jacobian is not needed)."""
        z = np.asarray(z, float)
        th = self.theta0.copy()
        th[self.fi] = z[: self.fi.size] * self.s_theta[self.fi]
        q0 = self.q0s.copy()
        q0[self.qmask] += Q0_SCALE * z[self.fi.size:]
        if self.follows:
            last = self._followed_at
            if derivatives or (last is not None and np.array_equal(last[0], th)):
                q0[:, self.follow_idx] = self.followed(th)[0]
            else:
                q0[:, self.follow_idx] = self.problem.followed_states(
                    th, self.q0s, derivatives=False)[0]
        return th, q0

    def followed(self, theta):
        """:meth:`IdentificationProblem.followed_states` at θ (the last θ's are kept)."""
        last = self._followed_at
        if last is None or not np.array_equal(last[0], theta):
            last = self._followed_at = (np.array(theta, float),
                                    *self.problem.followed_states(theta, self.q0s))
        return last[1], last[2]

    def bounds(self):
        p = self.problem
        lb = np.concatenate([p.lower[self.fi] / self.s_theta[self.fi], np.full(self.nq, -np.inf)])
        ub = np.concatenate([p.upper[self.fi] / self.s_theta[self.fi], np.full(self.nq, np.inf)])
        if np.all(np.isinf(lb)) and np.all(np.isinf(ub)):
            return None
        return lb, ub

    def fun(self, z):
        """J(z) from the cost program (the line-search optimizers' objective; the last
        z's value is kept: a line search may ask again for its accepted point)."""
        z = np.asarray(z, float)
        last = getattr(self, "_last_fun", None)
        if last is not None and np.array_equal(last[0], z):
            return last[1]
        th, q0 = self.unpack(z, derivatives=False)
        if self._bad_gains(q0):
            return np.inf
        s = self.stability.value(th) if self.stability is not None else 0.0
        rg = self.gain_prior_rows(th, q0, jacobian=False)[0]
        f = self.cost.value(th, q0) + s + 0.5 * float(rg @ rg)
        self._last_fun = (z.copy(), f)
        return f

    def fun_grad(self, z):
        th, q0 = self.unpack(z)
        if self._bad_gains(q0):  # as fun: invalid, no simulation
            return np.inf, np.full(self.size, np.nan)
        J, gt, gq = self.cost.value_and_grad(th, q0)
        if self.follows:  # q0 entries set from θ: the chain rule through them
            gt = np.asarray(gt) + np.einsum(
                "er,erp->p", np.asarray(gq)[:, self.follow_idx], self.followed(th)[1])
        if self.stability is not None:
            Js, gs = self.stability.value_and_grad(th)
            J, gt = J + Js, np.asarray(gt) + gs
        rg, Jg = self.gain_prior_rows(th, q0)
        grad = np.concatenate([gt[self.fi] * self.s_theta[self.fi],
                               (gq * Q0_SCALE)[self.qmask]]) + Jg.T @ rg
        return J + 0.5 * float(rg @ rg), grad

    def residual_fun(self, z):
        """J(z) = ½‖r(z)‖² (inf when a shift leaves the model's valid region or a gain is
        ≤ 0): :meth:`fun` from the residual program that Gauss-Newton evaluates anyway.
        The residuals of the last z are kept: an accepted trial point's Jacobian is the
        next step's.  A rejected trial point costs a Jacobian (≈ 3× a forward
        simulation); evaluating trial points by :meth:`residual_vector` instead, and the
        Jacobian only once accepted, was measured as a wash (accepted points then cost
        both: 0.99 against 0.92 s of evaluations over the Fig. 2 fit without gains).  It
        runs on the client, also when the problem has a cluster backend."""
        if ((self._gpos.size or self.problem.gains_follow)  # (unpack: cached, the
                and self._bad_gains(self.unpack(z)[1])):  # residuals need its derivatives)
            return np.inf
        r, _ = self.residuals(z)
        with np.errstate(over="ignore", invalid="ignore"):  # a diverged trial point
            f = 0.5 * float(r @ r)
        return f if self._residuals_at(z)[3] and np.isfinite(f) else np.inf

    def residual_fun_grad(self, z):
        """(J, Jᵀr): J from :meth:`residual_fun` and the gradient as Jᵀr of the
        residuals' forward-mode Jacobian (equal to :meth:`fun_grad`'s to rounding,
        tested): it needs no adjoint program (one compile less, one solve less per
        iteration)."""
        f = self.residual_fun(z)
        if not np.isfinite(f):
            return np.inf, np.full(self.size, np.nan)
        r, Jr = self.residuals(z)
        return f, Jr.T @ r

    def residuals(self, z):
        """Weighted residual vector r (½‖r‖² = J) and its Jacobian wrt z (the last z's
        are kept: Gauss-Newton asks for them twice)."""
        last = self._residuals_at(z)
        if last is None:
            z = np.asarray(z, float)
            last = self._last_residuals = (z.copy(), *self._residuals(z))
        return last[1], last[2]

    def states(self, z) -> np.ndarray:
        """Simulated states (E, K, n) at z: those of the last residual evaluation when z
        is its point (no new simulation), else :meth:`IdentificationProblem.predict`."""
        last = self._residuals_at(z)
        return last[4] if last is not None else self.problem.predict(*self.unpack(z))

    def _residuals_at(self, z):
        """The kept (z, r, Jr, valid, states) if they are z's, else None."""
        last = getattr(self, "_last_residuals", None)
        return last if last is not None and np.array_equal(last[0], z) else None

    def residual_vector(self, z) -> np.ndarray:
        """r(z) alone, from a forward simulation (no sensitivities: about a third of
        :meth:`residuals`' cost); non-finite where a shift leaves the valid region.
        Gauss-Newton's geodesic probe."""
        th, q0 = self.unpack(z, derivatives=False)
        if self._bad_gains(q0):  # as residual_fun: invalid (no simulation needed)
            rows = self._prior_rows(th, q0)[0]
            return np.full(self.problem.y.size + sum(a.size for a in rows), np.nan)
        return np.concatenate([self._data_rows(self.problem.predict(th, q0)),
                               *self._prior_rows(th, q0)[0]])

    def _bad_gains(self, q0) -> bool:
        """A gain the fit sets - estimated, or calibrated at θ (nuisance_fit="pre_window")
        - that is not a positive number: the point is invalid (the gain prior is log g; a
        calibration that failed on a diverging pre-command window gives NaN, whose cost
        was NaN instead of inf)."""
        p, q0 = self.problem, np.asarray(q0)
        if p.gains_follow:
            g = q0[:, p.gain_idx]
        elif self._gpos.size:
            g = q0[self.gmask]
        else:
            return False
        return bool(np.any(~(g > 0)))

    def _data_rows(self, states):
        """The data residual rows √w_k Lqᵀ(ŷ_k − y_k) (Q = Lq Lqᵀ) of simulated states."""
        p = self.problem
        return (self._sw * _weigh(states[..., p.meas_idx] - p.y, self._Lq)).reshape(-1)

    def _weighted_sensitivities(self, z):
        """(θ, q0, states, valid, T, Q) at z: the data rows' Jacobian, weighted as the rows
        are, per shift - T (E, K·m, free θ) in z's θ scale, Q (E, K·m, n) in its q0 scale
        (every state; the free ones are picked by the caller)."""
        p = self.problem
        th, q0 = self.unpack(z)
        states, valid, jt, jq = sensitivities(p, th, q0)
        if self.follows:
            jt = p.chain_q0(jt, jq, self.followed(th)[1])
        E, K, m = p.y.shape
        sw, Lq = self._sw, self._Lq
        T = (sw[..., None] * _weigh(jt[..., self.fi], Lq, axis=-2)
             * self.s_theta[self.fi]).reshape(E, K * m, self.fi.size)
        Q = (sw[..., None] * _weigh(jq, Lq, axis=-2) * Q0_SCALE).reshape(E, K * m, -1)
        return th, q0, states, valid, T, Q

    def _residuals(self, z):
        if self.arrow:
            return self._arrow_residuals(z)
        th, q0, states, valid, T, jqs = self._weighted_sensitivities(z)
        r = self._data_rows(states)
        E, R, n = jqs.shape
        Jt = T.reshape(-1, self.fi.size)
        Jq = np.zeros((E * R, E * n))
        for e in range(E):
            Jq[e * R:(e + 1) * R, e * n:(e + 1) * n] = jqs[e]
        Jr = np.hstack([Jt, Jq[:, self.qmask.reshape(-1)]])
        rows_r, rows_J = self._prior_rows(th, q0, Jr.shape[1])
        return (np.concatenate([r, *rows_r]), np.vstack([Jr, *rows_J]), bool(np.all(valid)),
                states)

    def _arrow_residuals(self, z):
        """:meth:`_residuals` with the Jacobian as an :class:`~shiftlab.identify.arrow.
        ArrowJacobian` (the same rows in the same order, tested against the dense one)."""
        from shiftlab.identify.arrow import ArrowJacobian, RowGroup

        p = self.problem
        th, q0, states, valid, T, jqs = self._weighted_sensitivities(z)
        E, R, _ = jqs.shape
        nt, cols = self.fi.size, self._qcols
        c = cols.shape[1]
        st = self.s_theta[self.fi]
        Q = np.take_along_axis(jqs, cols[:, None, :], axis=2)
        groups = [RowGroup(np.arange(E * R).reshape(E, R), T, Q)]
        rows_r = self._prior_rows(th, q0)[0]  # values: [gain, stability, R̄, R0 rows]
        at = E * R

        def rows(n_per_shift):
            nonlocal at
            out = at + np.arange(E * n_per_shift).reshape(E, n_per_shift)
            at += E * n_per_shift
            return out

        rg = rows_r[0]
        if rg.size:  # gain prior √c·log g: per shift, on its own (estimated) gains; gains
            ng = rg.size // E  # that follow θ come with estimate_q0="rule": no arrow
            g = q0[self.gmask].reshape(E, ng)
            Qg = np.zeros((E, ng, c))
            states_g = np.array([np.flatnonzero(m) for m in self.gmask])  # (E, ng)
            loc = np.array([np.searchsorted(cols[e], states_g[e]) for e in range(E)])
            Qg[np.arange(E)[:, None], np.arange(ng)[None, :], loc] = \
                np.sqrt(self._gc) / g * Q0_SCALE
            groups.append(RowGroup(rows(ng), None, Qg))
        shared_G = []  # rows of θ alone, in _prior_rows' order: stability, θ̄
        if self.stability is not None:
            shared_G.append(self.stability.residuals(th)[1][:, self.fi] * st)
        if self._Lbar is not None:
            shared_G.append(self._Lbar.T[:, self.fi] * st)
        n_shared = sum(g.shape[0] for g in shared_G)
        shared_rows = at + np.arange(n_shared)
        at += n_shared
        if self._L0 is not None:  # R0: each shift's measured q0 against its first samples
            idx = list(p.meas_idx)
            Q0 = np.zeros((E, len(idx), c))
            for e in range(E):
                free = np.isin(idx, cols[e])
                loc = np.searchsorted(cols[e], np.asarray(idx)[free])
                Q0[e][:, loc] = self._L0.T[:, free] * Q0_SCALE
            groups.append(RowGroup(rows(len(idx)), None, Q0))
        G = np.vstack(shared_G) if shared_G else np.zeros((0, nt))
        r = np.concatenate([self._data_rows(states), *rows_r])
        J = ArrowJacobian(groups, shared_rows, G, at, nt, E, c)
        return r, J, bool(np.all(valid)), states

    def _prior_rows(self, theta, q0, ncols=None):
        """The residual rows after the data's - gain prior, stability penalty, θ̄ prior
        (R̄), initial-state prior (R0) - and their Jacobians wrt z (``ncols`` columns;
        None: the rows alone, and an empty Jacobian list)."""
        p, th = self.problem, theta
        jac = ncols is not None
        rg, Jg = self.gain_prior_rows(th, q0, jacobian=jac)
        rows_r, rows_J = [rg], [Jg]
        if self.stability is not None:
            if jac:
                rs, Js = self.stability.residuals(th)
                Jsz = np.zeros((rs.size, ncols))
                Jsz[:, : self.fi.size] = Js[:, self.fi] * self.s_theta[self.fi]
                rows_J.append(Jsz)
            else:  # the value program: a quarter of the Jacobian's cost
                rs = self.stability.residual_rows(th)
            rows_r.append(rs)
        L = self._Lbar
        if L is not None:
            ref = np.asarray(self.cost.data.theta_ref)
            rows_r.append(L.T @ (th - ref))
            if jac:
                Jp = np.zeros((L.shape[1], ncols))
                Jp[:, : self.fi.size] = (L.T)[:, self.fi] * self.s_theta[self.fi]
                rows_J.append(Jp)
        L0 = self._L0
        if L0 is not None:
            E, n, idx = p.n_experiments, p.model.n_states, p.meas_idx
            y0 = np.asarray(self.cost.data.y0)
            for e in range(E):
                rows_r.append(L0.T @ (q0[e, idx] - y0[e]))
                if jac:
                    Je = np.zeros((len(idx), E, n))
                    Je[:, e, idx] = L0.T * Q0_SCALE
                    rows_J.append(np.hstack([
                        np.zeros((len(idx), self.fi.size)),
                        Je.reshape(len(idx), -1)[:, self.qmask.reshape(-1)]]))
        return rows_r, (rows_J if jac else [])


def _check_unique_names(train, validate):
    """The fit metrics are keyed by Experiment name within a split: two shifts of one name
    in the training (or in the validation) set would lose one's numbers, so refuse them.
    A training shift may also be validated (its own split)."""
    for split, exps in (("training", train), ("validation", validate)):
        seen = set()
        for e in exps:
            if e.name in seen:
                raise ConfigError(f"two {split} shifts are named `{e.name}`; give each "
                                  "Experiment its own `name`")
            seen.add(e.name)


def _weigh(a, L, axis=-1):
    """a with its channel axis mapped by Lᵀ (x -> Lᵀx); a diagonal L scales."""
    a = np.moveaxis(np.asarray(a, float), axis, -1)
    d = np.diag(L)
    out = a * d if np.array_equal(L, np.diag(d)) else a @ L
    return np.moveaxis(out, -1, axis)


def psd_factor(M) -> np.ndarray:
    """L with M = L Lᵀ for a symmetric positive semi-definite weight (a channel weighted
    0, a singular R0): sqrt of a diagonal, else from eigh with eigenvalues clipped at 0
    (Cholesky refuses singular weights)."""
    M = np.atleast_2d(np.asarray(M, float))
    d = np.diag(M)
    if np.array_equal(M, np.diag(d)):
        return np.diag(np.sqrt(np.maximum(d, 0.0)))
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    return V * np.sqrt(np.maximum(lam, 0.0))


def start_point(problem: IdentificationProblem, init: str = "equation-error", theta0=None,
                *, via_residuals: bool = False):
    """(θ0, info): the equation-error fit (default) or the model's nominal θ.

    The equation-error θ is checked by simulating it (``info["cost"]``: the objective,
    data + gain prior + stability penalty, at first-sample q0 with the problem's θ̄, R̄;
    the nominal or given θ if it leaves the valid region).  via_residuals: check it with
    the residual program a Gauss-Newton fit compiles anyway (client-side, dense
    Jacobian); else with :meth:`IdentificationProblem.objective` (blocked, on the
    problem's backend).
    """
    from shiftlab.identify.initial import equation_error

    base = problem.model.nominal_theta() if theta0 is None else np.asarray(theta0, float)
    if init == "nominal" or theta0 is not None and init != "equation-error":
        return np.asarray(base, float), {"method": "given" if theta0 is not None else "nominal"}
    th, info = equation_error(problem.without_nuisance() if problem.nuisance else problem,
                              theta_base=base)
    info["method"] = "equation-error"
    J = _objective(problem, th, via_residuals)
    info["cost"] = J
    if not np.isfinite(J):  # the linear fit simulates badly: fall back, say so
        Jb = _objective(problem, base, via_residuals)
        info["fallback"] = info.get("fallback", []) + [
            "equation-error θ simulates outside the valid region; using "
            + ("the given θ" if theta0 is not None else "the nominal θ")]
        info["cost"] = Jb
        return np.asarray(base, float), info
    return th, info


def _objective(problem: IdentificationProblem, theta, via_residuals: bool) -> float:
    """J + gain prior + stability penalty at θ with first-sample q0 (θ̄, R̄ as
    ``problem.cost()``); inf outside the valid region."""
    q0 = problem.initial_states(theta)
    if not via_residuals and not problem.gains_follow:
        return problem.objective(theta, q0)
    v = Variables(problem, theta, q0, problem.cost())  # gains that follow θ: its own
    z = v.pack(theta, q0)
    return v.residual_fun(z) if via_residuals else v.fun(z)


def structural_options(model) -> dict:
    """A model's structural options for result.json (Combined's; {} for other models)."""
    from shiftlab.models import Combined

    return model.options() if isinstance(model, Combined) else {}


def fit(problem: IdentificationProblem, *, theta0=None, q0=None, optimizer=None,
        init: str = "equation-error", validate=(), callback=None, covariance: bool = True,
        polish: bool = False, options: dict | None = None,
        train_validated: bool = True) -> FitResult:
    """Identify θ (and every shift's q0) of ``problem``.

    theta0: start θ (default: equation-error fit; ``init="nominal"`` uses the model's
    nominal θ).  optimizer: an optimizer object (default: the one ``IdentifyOptions`` and
    the CLI default to, Gauss-Newton/LM, chosen by measurement).  validate:
    held-out Experiments simulated from their first samples.  callback(it, J, |g|) is
    called once per iteration.  polish: finish with a few Gauss-Newton steps.
    train_validated: with two or more shifts and per-shift estimates, also validate the
    training shifts as held-out ones (``fit["train_validated"]``; a warning when that is
    more than 10 points below the training fit); False skips it (internal refits).
    """
    validate = list(validate or ())
    _check_unique_names(problem.experiments, validate)
    timings = {}
    t_all = time.perf_counter()
    # the Gauss-Newton steps of this fit (the default optimizer's, the polish's)
    geodesic = resolve_geodesic((options or {}).get("geodesic", "auto"), problem.n_experiments)
    if optimizer is None:
        from shiftlab.identify.options import IdentifyOptions

        d = IdentifyOptions()
        optimizer = make_optimizer(d.optimizer, geodesic=geodesic, max_iter=d.max_iter,
                                   gtol=d.gtol, ftol=d.ftol)
    gn = isinstance(optimizer, GaussNewton)
    # a Gauss-Newton fit's programs compile while its start is computed (a canonical
    # torque path's problem has the same ones); a failure cancels those not started
    pending = precompile_fit(problem, optimizer.geodesic) if gn else []
    with cancel_on_error(pending):
        t0 = time.perf_counter()
        if theta0 is None:
            th0, init_info = start_point(problem, init, via_residuals=gn)
        else:
            th0, init_info = np.asarray(theta0, float), {"method": "given"}
            if init == "equation-error-free":
                th0, init_info = start_point(problem, "equation-error", theta0, via_residuals=gn)
        if problem.torque_path == "canonical":
            th0, q0, problem, init_info = _canonical_start(problem, th0, q0, init_info)
        timings["init_s"] = time.perf_counter() - t0
        q0s = problem.initial_states(th0) if q0 is None else np.asarray(q0, float)
        if q0 is not None and problem.follow_idx:
            what = [w for w, on in (
                ("its unmeasured states by the first-sample rule", bool(problem.rule_idx)),
                ("its gains by the pre-window calibration", problem.gains_follow)) if on]
            how = ("nuisance_fit='joint' and estimate_q0='unmeasured'" if problem.gains_follow
                   else "estimate_q0='unmeasured'")
            warnings.warn(f"the given q0 is replaced at every θ ({' and '.join(what)}); pass "
                          f"{how} to start from (and estimate) them", stacklevel=2)
        ref = problem.theta_ref if problem.theta_ref is not None else th0
        Rbar = problem.Rbar
        if np.ndim(Rbar) == 0:
            Rbar = float(Rbar) * np.diag(1.0 / theta_scale(th0) ** 2)
        cost = problem.cost(theta_ref=ref, Rbar=Rbar)
        v = Variables(problem, th0, q0s, cost)
        z0 = v.pack(th0, q0s)
        # Gauss-Newton's gradient is Jᵀr from the Jacobian it forms anyway; the line-search
        # optimizers use the adjoint
        fun, fun_grad = (v.residual_fun, v.residual_fun_grad) if gn else (v.fun, v.fun_grad)
        t0 = time.perf_counter()
        J0 = fun_grad(z0)[0]  # compiles the forward and the gradient's program once
        # (a Gauss-Newton fit from the equation-error start compiled its one program while
        # checking the start: its compile time is in init_s, and jit_s is ~0)
        timings["jit_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        res: OptimizeResult = optimizer.minimize(fun, fun_grad, z0, bounds=v.bounds(),
                                                 callback=callback, residuals=v.residuals,
                                                 residual_vector=v.residual_vector)
        hist_c, hist_g = list(res.cost_history), list(res.grad_norm_history)
        if polish and res.status != Status.INVALID_START and not gn:
            r2 = GaussNewton(max_iter=30, gtol=getattr(optimizer, "gtol", 1e-9),
                             geodesic=geodesic).minimize(
                v.residual_fun, v.residual_fun_grad, res.x, bounds=v.bounds(),
                residuals=v.residuals, residual_vector=v.residual_vector)
            if np.isfinite(r2.fun) and r2.fun <= res.fun:
                hist_c += r2.cost_history[1:]
                hist_g += r2.grad_norm_history[1:]
                res = OptimizeResult(r2.x, r2.fun, r2.jac, res.nit + r2.nit, res.nfev + r2.nfev,
                                     res.ngev + r2.ngev, r2.status,
                                     f"{res.message}; polished by Gauss-Newton: {r2.message}")
        timings["optimize_s"] = time.perf_counter() - t0
    theta, q0 = v.unpack(res.x)
    model = problem.model
    names = list(model.param_names)
    warn = list(getattr(problem, "notes", []))  # the data's (e.g. shifts cut short)
    warn += [f"{e.name}: its file gives no shift command time; the loader placed it at "
             f"t = {e.command_time:.4f} s, {e.metadata.get('command_time_source', '')}; "
             + command_hint(e.metadata.get("source", e.name))
             for e in [*problem.experiments, *validate]
             if e.metadata.get("command_time_located")]  # (not a file import wrote)
    # --- training metrics
    t0 = time.perf_counter()
    states = v.states(res.x)
    yhat = states[..., problem.meas_idx]
    metrics = {"train": {}, "validate": {}}
    for e, exp in enumerate(problem.experiments):
        metrics["train"][exp.name] = channel_metrics(problem.y[e], yhat[e], problem.measured,
                                                     problem.scales)
    vstates = None
    vnames = []
    vq0 = None
    if validate:
        vres = validation(problem, theta, list(validate))
        metrics["validate"] = vres["metrics"]
        if "metrics_plain" in vres:
            metrics["validate_plain"] = vres["metrics_plain"]
        vstates, vq0 = vres["states"], vres["q0"]
        vnames = [e.name for e in validate]
        seen = {e.digest(): e.name for e in problem.experiments}
        for e in validate:  # a "held-out" shift that was trained on scores what it learnt
            twin = seen.get(e.digest())
            if twin is not None:
                warn.append(f"validation shift {e.name} has the same data as training shift "
                            f"{twin}: its fit is not a held-out score")
        for e, st in zip(validate, vstates, strict=True):  # say why a fit is -inf
            bad = np.flatnonzero(np.isnan(st[: e.time.size]).any(axis=-1))
            if bad.size:
                warn.append(f"validation shift {e.name}: the model's simulation left its "
                            f"valid region at t = {e.time_from_command[bad[0]]:.3g} s "
                            "(diverged), so its fit is -inf; the identified model does not "
                            "carry over to this shift (see fit.train_validated and the "
                            "stability warning)")
        for name, info in zip(vnames, vres.get("calibration", ()), strict=False):
            if "note" in info:
                warn.append(f"validation shift {name}: engine-torque gain calibration: "
                            f"{info['note']}")
    if train_validated and problem.n_experiments >= 2 and problem.q0_mask.any():
        metrics["train_validated"] = validation(problem, theta, problem.experiments)["metrics"]
        _warn_train_validated(metrics, problem, warn)
    timings["validate_s"] = time.perf_counter() - t0
    # --- uncertainty
    ci, std, poor, noise, cov, corr = {}, {}, [], {}, None, None
    if covariance and np.isfinite(res.fun):
        t0 = time.perf_counter()
        try:
            u = gauss_newton_covariance(problem, theta, q0, v)
            cov, corr, noise = u["covariance"], u["correlation"], u["noise_std"]
            for j, k in enumerate(np.flatnonzero(problem.free)):
                s = float(np.sqrt(max(cov[j, j], 0.0)))
                std[names[k]] = s
                ci[names[k]] = [theta[k] - 1.96 * s, theta[k] + 1.96 * s]
            poor = u["poorly_identifiable"]
            if poor:
                warn.append(f"poorly identifiable (95 % CI wider than the value, or in a "
                            f"flat direction of the cost): {', '.join(poor)}")
        except np.linalg.LinAlgError as e:  # pragma: no cover - defensive
            warn.append(f"covariance not computed: {e}")
        timings["covariance_s"] = time.perf_counter() - t0
    stab = _stability_info(problem, theta, warn)
    timings["total_s"] = time.perf_counter() - t_all
    for w in warn:
        warnings.warn(w, stacklevel=2)
    fitpct = {k: {e: {c: m["fit"] for c, m in d.items()} for e, d in metrics[k].items()}
              for k in metrics}
    return FitResult(
        model=model.name, param_names=names, theta=model.theta_to_dict(theta),
        free=[names[k] for k in np.flatnonzero(problem.free)],
        state_names=list(model.state_names), measured=list(problem.measured),
        q0={exp.name: dict(zip(model.state_names, map(float, q0[e]), strict=True))
            for e, exp in enumerate(problem.experiments)},
        digests={exp.name: exp.digest() for exp in problem.experiments},
        setup=problem.setup(),
        model_options=structural_options(problem.base_model),
        nuisance=_nuisance_info(problem, q0, vq0, vnames), stability=stab,
        cost=float(res.fun), cost_start=float(J0), grad_norm=float(np.linalg.norm(res.jac)),
        iterations=int(res.nit), nfev=int(res.nfev), status=res.status.value,
        message=res.message, optimizer=getattr(optimizer, "name", type(optimizer).__name__),
        scales=problem.scales.to_dict(), fit=fitpct, metrics=metrics, ci=ci, std=std,
        poorly_identifiable=poor, noise_std=noise, warnings=warn, timings=timings,
        init=_jsonable_info(init_info), roles=problem.roles.to_dict(), train=problem.names,
        validate=vnames, options=_recorded_options(options, optimizer, geodesic),
        theta_array=theta,
        q0_array=q0,
        cost_history=np.array(hist_c), grad_norm_history=np.array(hist_g),
        covariance=cov, correlation=corr, train_states=states, validate_states=vstates,
        t=problem.t)


def _recorded_options(options, optimizer, geodesic: bool) -> dict:
    """result.json's ``options``: the run's, with the Gauss-Newton steps taken (the
    optimizer's, else the polish's; profile refits and resumes take the same)."""
    steps = optimizer.geodesic if isinstance(optimizer, GaussNewton) else geodesic
    return {**(options or {}), "geodesic": bool(steps)}


def _canonical_start(problem, th0, q0, info):
    """θ0 (and q0) in the torque path's canonical form; the problem with its 6 fixed."""
    from shiftlab.errors import ModelError
    from shiftlab.identify.canonical import CANONICAL_FIXED, to_canonical

    model = problem.base_model
    try:
        if q0 is None:
            th = to_canonical(model, th0)
        else:
            th, q0 = to_canonical(model, th0, q0)
        info = dict(info, torque_path="canonical form (6 entries fixed)")
    except ModelError as e:  # unobservable start: the nominal θ's torque path instead
        th = to_canonical(model, np.where(_path_mask(model), model.nominal_theta(), th0))
        q0 = None  # its hidden states belonged to the other torque path
        msg = f"start's torque path has no canonical form ({e}); started from the nominal one"
        info = dict(info, torque_path=msg)
        warnings.warn(msg, stacklevel=3)
    return th, q0, problem.with_free(problem.free & ~_path_mask(model, CANONICAL_FIXED)), info


def _path_mask(model, names=None):
    from shiftlab.identify.canonical import torque_path_names

    names = torque_path_names() if names is None else names
    return np.isin(np.array(model.param_names), list(names))


def _stability_info(problem, theta, warn: list) -> dict:
    """Largest Re λ of ∂f/∂q per block at the training points; warns when positive."""
    try:
        info = problem.stability_penalty("all").report(theta)
        pen = problem.stability_penalty()
    except Exception as e:  # noqa: BLE001 - a diagnostic must not fail the fit
        return {"error": str(e)}
    info["mode"] = problem.stability_mode
    info["constrained"] = ([] if pen is None else
                           [[problem.base_model.state_names[i] for i in b] for b in pen.blocks])
    # value_and_grad: the program the fit compiled (value alone would compile another)
    info["penalty"] = pen.value_and_grad(theta)[0] if pen is not None else 0.0
    from shiftlab.identify.stability import UNSTABLE_TOL

    bad = [b for b in info["blocks"] if b["max_real_eig_1_s"] > UNSTABLE_TOL]
    if bad:
        warn.append("the identified model is unstable at training-data states ("
                    + "; ".join(f"{'/'.join(b['states'])}: max Re λ = "
                                f"{b['max_real_eig_1_s']:+.2f} 1/s" for b in bad)
                    + "): it may diverge on other shifts or inputs"
                    + ("" if problem.stability_mode == "all" else
                       " (`[identify] stability = \"all\"` constrains it: on plant data "
                       "that was needed for the combined model, and it validated worse for "
                       "the converter alone; docs/identification_results.md)"))
    return info


#: warn when the training shifts, validated as held-out ones, fit this many points (NRMSE
#: %, median over the shifts) worse than with their estimated start values and gains
TRAIN_VALIDATED_GAP = 10.0


def _warn_train_validated(metrics, problem, warn) -> None:
    """Warn when the fit leans on per-shift estimates that a new shift will not get."""
    def med(split, c):
        return float(np.median([d[c]["fit"] for d in metrics[split].values()]))

    worse = [(c, med("train", c), med("train_validated", c)) for c in problem.measured]
    worse = [w for w in worse if not w[2] >= w[1] - TRAIN_VALIDATED_GAP]
    if not worse:
        return
    gains = bool(problem.nuisance) and not problem.gains_follow
    starts = problem.estimate_q0 in ("unmeasured", "all")
    what = " and ".join(w for w, on in (("start values", starts), ("gains", gains)) if on)
    tips = ([] if not gains else ['nuisance_fit = "pre_window"']) + (
        [] if not starts else ['estimate_q0 = "rule" (for shifts that start quasi-steady)'])
    warn.append(
        "the training shifts, validated as held-out ones (first-sample start"
        + (", gain calibrated on the pre-command window" if problem.nuisance else "")
        + "), fit " + ", ".join(f"{c} {fit_text(v)} (median) against {fit_text(t)}"
                                for c, t, v in worse)
        + f" with their estimated {what}: the fit leans on per-shift estimates a new shift "
        "will not get (result.json fit.train_validated); try " + " and ".join(tips))


def _nuisance_info(problem, q0, vq0, vnames) -> dict:
    if not problem.nuisance:
        return {}
    gi = problem.gain_idx

    def d(q, names):
        return {n: dict(zip(problem.nuisance, map(float, q[i, gi]), strict=True))
                for i, n in enumerate(names)}

    from shiftlab.identify.nuisance import PROTOCOL, PROTOCOL_PRE_WINDOW

    out = {"inputs": list(problem.nuisance), "weight": problem.nuisance_weight,
           "sigma": problem.nuisance_sigma, "fit": problem.nuisance_fit,
           "protocol": PROTOCOL_PRE_WINDOW if problem.gains_follow else PROTOCOL,
           "train": d(q0, problem.names)}
    if vq0 is not None:
        out["validate"] = d(vq0, vnames)
    return out


def _jsonable_info(info):
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in info.items()}


def validation(problem: IdentificationProblem, theta, experiments,
               calibrate: bool = True) -> dict:
    """Simulate held-out ``experiments`` with θ under ``problem``'s settings and score them.

    Protocol: q0 by the first-sample rule; with nuisance gains, each shift's gain is
    calibrated on its pre-command window only (t < 0,
    :meth:`IdentificationProblem.pre_window_gains`, the calibration
    ``nuisance_fit = "pre_window"`` trains with), then the whole shift is
    simulated.  Returns {"metrics", "states", "q0", "gains"} and, with nuisance,
    "metrics_plain" / "states_plain" (gain = 1: the plain first-sample validation).
    Shifts on different time grids (window, length) are simulated group by group, each on
    its own grid: "states" is then NaN-padded to the longest, "problem" is None and
    "problems" holds one problem per grid.
    """
    exps = list(experiments)
    same = len(exps) == len(problem.experiments) and all(  # the training shifts: their
        a is b for a, b in zip(exps, problem.experiments, strict=True))  # data as it is
    if same:
        return _validation(problem, problem, theta, calibrate)
    groups: dict = {}  # shifts of one time grid are simulated together, each on its own
    for i, e in enumerate(exps):
        groups.setdefault(_grid_key(e.time_from_command), []).append(i)
    if len(groups) == 1:
        return _validation(problem, problem.with_experiments(exps), theta, calibrate)
    parts = [(idx, _validation(problem, problem.with_experiments([exps[i] for i in idx]),
                               theta, calibrate)) for idx in groups.values()]
    return _merge_validations(parts, len(exps))


def _grid_key(t) -> tuple:
    """A shift's time grid: (first sample, step, samples), to 1 µs."""
    t = np.asarray(t, float)
    return (round(float(t[0]), 6), round(float(np.median(np.diff(t))), 6), int(t.size))


def _merge_validations(parts, n) -> dict:
    """One validation result from groups [(indices, result)]: per-shift entries in the
    shifts' order, states NaN-padded to the longest grid."""
    K = max(r["states"].shape[1] for _, r in parts)
    out = {"problem": None, "problems": [r["problem"] for _, r in parts]}  # one per grid
    for key in ("metrics", "metrics_plain"):
        if key in parts[0][1]:
            order = sorted((i, name, m) for idx, r in parts
                           for i, (name, m) in zip(idx, r[key].items(), strict=True))
            out[key] = {name: m for _, name, m in order}
    for key in ("states", "states_plain", "q0", "gains"):
        if key not in parts[0][1]:
            continue
        first = np.asarray(parts[0][1][key])
        shape = (n, K, *first.shape[2:]) if key.startswith("states") else (n, *first.shape[1:])
        a = np.full(shape, np.nan)
        for idx, r in parts:
            v = np.asarray(r[key])
            if key.startswith("states"):
                a[idx, : v.shape[1]] = v
            else:
                a[idx] = v
        out[key] = a
    if "calibration" in parts[0][1]:
        cal = [None] * n
        for idx, r in parts:
            for i, c in zip(idx, r["calibration"], strict=True):
                cal[i] = c
        out["calibration"] = cal
    return out


def _validation(problem, vp, theta, calibrate) -> dict:
    """:func:`validation` of the shifts of ``vp`` (one grid), under ``problem``."""
    q0 = vp.initial_states(theta)

    def score(q):
        st = vp.predict(theta, q)
        yh = st[..., vp.meas_idx]
        return st, {e.name: channel_metrics(vp.y[i], yh[i], vp.measured, vp.scales)
                    for i, e in enumerate(vp.experiments)}

    st, met = score(q0)
    out = {"metrics": met, "states": st, "q0": q0, "problem": vp}
    if vp.gain_idx and calibrate:
        gains, _, _, info = problem.pre_window_gains(  # nuisance_fit="pre_window" trains
            theta, q0, vp, derivatives=False, failed="one")  # with the same calibration
        q1 = q0.copy()
        q1[:, vp.gain_idx] = gains
        st1, met1 = score(q1)
        out.update(metrics=met1, states=st1, q0=q1, metrics_plain=met, states_plain=st,
                   gains=gains, calibration=info)
    return out


def evaluate(model, theta, experiments, measured=None, scales=None, substeps: int = 1,
             savgol_window: int = 11, q0=None) -> dict:
    """Simulate ``experiments`` with θ from their first samples (or ``q0``) and score them.

    Returns {"metrics": {shift: {channel: {...}}}, "states": (E, K, n), "q0": (E, n),
    "problem": the IdentificationProblem holding their data}.
    """
    vp = IdentificationProblem(model, experiments, measured=measured, scales=scales,
                               substeps=substeps, savgol_window=savgol_window)
    q0v = vp.initial_states(theta) if q0 is None else np.asarray(q0, float)
    st = vp.predict(theta, q0v)
    yh = st[..., vp.meas_idx]
    out = {e.name: channel_metrics(vp.y[i], yh[i], vp.measured, vp.scales)
           for i, e in enumerate(vp.experiments)}
    return {"metrics": out, "states": st, "q0": q0v, "problem": vp}


def gauss_newton_covariance(problem: IdentificationProblem, theta, q0, variables=None,
                            rel_flat: float = 1e-24) -> dict:
    """Parameter covariance of the fitted θ (the fit's weighted least squares).

    Noise variance per channel σ²_c = Σ r²/(N_c − p·N_c/N) from the fit residuals.  The
    fit weights its residuals by √(w_k Q_c) (trapezoid × channel weight), which need not
    be 1/σ_c (``weighting = "variance"`` uses the signals' variances), so the covariance
    is the sandwich (JᵀWJ)⁻¹ JᵀWΣWJ (JᵀWJ)⁻¹; it is (JᵀΣ⁻¹J)⁻¹ when W ∝ Σ⁻¹.  The
    shifts' free q0 are nuisance parameters, marginalized: each shift's weighted rows are
    projected off its own q0 columns, J⊥ = (I − P_q) W^½ J_θ (the Schur complement).
    J⊥ (columns scaled by the fit's θ scale, ``variables.s_theta``, else max(|θ|, 5 % of
    the median)) is decomposed by SVD, never through the normal matrix: that squares the
    condition number, and on the canonical torque path (information eigenvalues down to
    1e-15 of the largest) it made CIs up to 40× too narrow (tests/test_canonical.py).
    Directions whose eigenvalue (singular value²) is below ``rel_flat`` of the largest
    are flat: a θ with a share > 0.1 of one gets an infinite variance.  Poorly
    identifiable: 95 % CI half-width > |θ| or such a share.  ``information_eigs``: the
    singular values² of J⊥ over the weighted residuals' variance (the Fisher information
    of θ/s_θ when W ∝ Σ⁻¹).  The gain, stability and R̄ prior rows are left out (a
    covariance of the data alone).
    """
    from shiftlab.adjoint.terms import trapezoid_weights

    p = problem
    yhat, jt, jq = output_jacobian(p, theta, q0)
    if p.follow_idx:
        jt = p.chain_q0(jt, jq, p.followed_states(theta, q0)[1])
    E, K, m = p.y.shape
    fi = np.flatnonzero(p.free)
    qmask = p.q0_mask
    res = yhat - p.y
    dof = p.residual_dof()
    sig2 = np.array([np.sum(res[..., c] ** 2) / max(dof * (1.0 / m), 1.0) for c in range(m)])
    sig2 = np.maximum(sig2, 1e-30)
    w = (np.asarray(variables.cost.data.w, float) if variables is not None
         else np.asarray(trapezoid_weights(p.t), float))
    Lq = variables._Lq if variables is not None else psd_factor(p.Q)
    sw = np.sqrt(w)[:, None, None]  # rows √w_k Lqᵀ(ŷ_k − y_k), as the fit weights them
    block = Lq.T @ np.diag(sig2) @ Lq  # covariance of Lqᵀ ε_k (m × m)
    sc = (variables.s_theta if variables is not None else theta_scale(theta))[fi]
    rows = []
    for e in range(E):  # q0 of shift e enters only shift e's rows
        Jte = (sw * _weigh(jt[e][..., fi], Lq, axis=-2)).reshape(K * m, fi.size) * sc
        Jqe = (sw * _weigh(jq[e][..., qmask[e]], Lq, axis=-2)).reshape(K * m, -1)
        if Jqe.shape[1]:
            U, Sq, _ = np.linalg.svd(Jqe, full_matrices=False)
            B = U[:, Sq > 1e-12 * max(Sq.max(), 1e-300)]
            Jte = Jte - B @ (B.T @ Jte)
        rows.append(Jte)
    U, S, Vt = np.linalg.svd(np.vstack(rows), full_matrices=False)
    keep = S > np.sqrt(rel_flat) * max(S.max() if S.size else 0.0, 1e-300)
    Uk, Sk, Vk = U[:, keep], S[keep], Vt[keep]
    Ub = Uk.reshape(E * K, m, -1)  # per sample: its m weighted rows
    wn = np.tile(w, E)
    meat = np.einsum("n,nai,ab,nbj->ij", wn, Ub, block, Ub)  # Uᵀ Σ_W U
    Cs = (Vk.T / Sk) @ meat @ (Vk / Sk[:, None])  # covariance of θ/s_θ, q0 marginalized
    Ct = Cs * np.outer(sc, sc)
    with np.errstate(invalid="ignore", divide="ignore"):
        dd = np.sqrt(np.abs(np.diag(Ct)))
        corr = Ct / np.outer(dd, dd)
    Vflat = np.vstack([Vt[~keep], _null_rows(Vt)])  # flat: small or no singular value
    share = np.sum(Vflat ** 2, axis=0) if Vflat.size else np.zeros(fi.size)
    flat_theta = np.flatnonzero(share > 0.1)
    names = [p.model.param_names[k] for k in fi]
    poor = {names[j] for j in flat_theta}
    Ct[flat_theta, flat_theta] = np.inf  # unbounded CI along a flat direction
    sd_t = np.sqrt(np.maximum(np.diag(Ct), 0.0))
    for j in range(fi.size):
        if not np.isfinite(sd_t[j]) or 1.96 * sd_t[j] > abs(theta[fi[j]]):
            poor.add(names[j])
    s2w = float(np.sum((np.sqrt(w)[None, :, None] * _weigh(res, Lq)) ** 2) / dof)
    info = np.sort(np.concatenate([S ** 2, np.zeros(max(fi.size - S.size, 0))])) / s2w
    return {"covariance": Ct, "correlation": corr,
            "noise_std": {c: float(np.sqrt(sig2[i])) for i, c in enumerate(p.measured)},
            "poorly_identifiable": [k for k in names if k in poor],
            "flat_directions": int(Vflat.shape[0]),  # its rows are orthonormal
            "information_eigs": info}


def _null_rows(Vt):
    """Orthonormal rows spanning the complement of Vt's rows (the Jacobian's null space
    when it has fewer rows than variables)."""
    r, c = Vt.shape
    if r >= c:
        return np.zeros((0, c))
    _, _, W = np.linalg.svd(np.vstack([Vt, np.zeros((c - r, c))]))
    return W[r:]

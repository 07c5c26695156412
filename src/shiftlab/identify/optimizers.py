"""Optimizers as interchangeable objects, all minimizing f(z) on normalized variables z.

* :class:`SteepestDescent` and :class:`NonlinearCG` (Polak-Ribière+ with restarts): the
  paper's method - a gradient-based direction scaled by a Brent line minimization
  (``scipy.optimize.minimize_scalar(method="bounded")`` on a bracket found by expansion).
* :class:`LBFGSB`: SciPy's L-BFGS-B with bounds, driven by the adjoint gradient.
* :class:`GaussNewton`: Levenberg-Marquardt on the residuals with their forward-mode
  Jacobian and geodesic acceleration (needs a ``residuals`` callable; the default of
  :func:`shiftlab.identify.fit`, chosen by ``benchmarks/bench_optimizers.py``, where it
  beat every other method and ``scipy.optimize.least_squares`` on the same Jacobian).

A point where the simulation leaves the valid region has f = inf.  Line searches treat it
as "too far" and backtrack; such a point is never accepted or returned.  Every optimizer
returns an :class:`OptimizeResult` with the best finite point it evaluated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from shiftlab.identify.arrow import normal_matrix


class Status(Enum):
    """Outcome of an optimization; ``.message`` is one line for humans."""

    CONVERGED = "converged"
    MAX_ITER = "max_iter"
    LINE_SEARCH_FAILED = "line_search_failed"
    INVALID_START = "invalid_start"
    FAILED = "failed"

    @property
    def message(self) -> str:
        return {
            "converged": "converged (gradient or cost change below tolerance)",
            "max_iter": "stopped at the iteration limit before converging",
            "line_search_failed": "line search found no decrease (at a minimum to precision)",
            "invalid_start": "the start point simulates outside the valid region",
            "failed": "optimizer failed",
        }[self.value]


@dataclass
class OptimizeResult:
    x: np.ndarray
    fun: float
    jac: np.ndarray
    nit: int
    nfev: int
    ngev: int
    status: Status
    message: str
    cost_history: list = field(default_factory=list)
    grad_norm_history: list = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def success(self) -> bool:
        return self.status in (Status.CONVERGED, Status.LINE_SEARCH_FAILED)


class _Tracker:
    """Counts evaluations, keeps the best finite point, reports progress."""

    def __init__(self, fun, fun_grad, callback):
        self._f, self._fg, self.callback = fun, fun_grad, callback
        self.nfev = self.ngev = self.ninvalid = 0
        self.best_x, self.best_f, self.best_g = None, np.inf, None
        self.costs, self.gnorms = [], []

    def f(self, x):
        self.nfev += 1
        v = float(self._f(x))
        if not np.isfinite(v):
            self.ninvalid += 1
            return np.inf
        if v < self.best_f and self.best_g is None:
            pass
        return v

    def fg(self, x):
        self.nfev += 1
        self.ngev += 1
        v, g = self._fg(x)
        v = float(v)
        g = np.asarray(g, float)
        if not np.isfinite(v) or not np.all(np.isfinite(g)):
            self.ninvalid += 1
            return np.inf, None
        if v <= self.best_f:
            self.best_x, self.best_f, self.best_g = np.array(x, float), v, g
        return v, g

    def state(self) -> dict:
        """Counters and histories, for a checkpoint."""
        return {"nfev": self.nfev, "ngev": self.ngev, "costs": list(self.costs),
                "gnorms": list(self.gnorms)}

    def restore(self, st: dict) -> None:
        self.nfev, self.ngev = int(st.get("nfev", 0)), int(st.get("ngev", 0))
        self.costs = [float(c) for c in st.get("costs", [])]
        self.gnorms = [float(c) for c in st.get("gnorms", [])]

    def note(self) -> str:
        """Honest status detail: how many trial points were rejected as invalid."""
        if not self.ninvalid:
            return ""
        return (f"; {self.ninvalid} trial point(s) simulated outside the valid region and "
                "were rejected (the best valid point is returned)")

    def iterate(self, f, g):
        self.costs.append(float(f))
        self.gnorms.append(float(np.linalg.norm(g)))
        if self.callback is not None:
            self.callback(len(self.costs) - 1, float(f), float(np.linalg.norm(g)))


class _Checkpointing:
    """Mixin: ``checkpoint`` (an object with ``save(it, x, state)``, e.g.
    :class:`shiftlab.checkpoint.Checkpoint`) is written after every iteration;
    ``resume`` (a dict ``{"iteration", "x", "state"}`` from ``Checkpoint.load()``)
    continues a run from its last checkpoint with the full optimizer state, so an
    interrupted + resumed run takes the same steps as an uninterrupted one."""

    def _save(self, it, x, tr, **state):
        if getattr(self, "checkpoint", None) is not None:
            self.checkpoint.save(it, x, {**tr.state(), "optimizer": self.name, **state})

    def _start(self, fun, fun_grad, x0, bounds, callback):
        """Common start: tracker, projected (or resumed) x, first f and g.

        Returns (tracker, lb, ub, x, resumed, f, g); ``g is None`` means the start point
        is invalid (see :meth:`_invalid_start`).
        """
        tr = _Tracker(fun, fun_grad, callback)
        lb, ub = (None, None) if bounds is None else bounds
        x = _project(np.asarray(x0, float), lb, ub)
        res = self._resumed(tr)
        if res is not None:
            x = res[1]
        f, g = tr.fg(x)
        return tr, lb, ub, x, res, f, g

    @staticmethod
    def _invalid_start(x, tr):
        return OptimizeResult(x, np.inf, np.zeros_like(x), 0, tr.nfev, tr.ngev,
                              Status.INVALID_START, Status.INVALID_START.message)

    def _resumed(self, tr):
        """(iteration, x, state) of ``self.resume`` with the tracker restored, or None."""
        r = getattr(self, "resume", None)
        if not r:
            return None
        st = dict(r["state"])
        if st.get("optimizer", self.name) != self.name:
            from shiftlab.errors import ConfigError

            raise ConfigError(f"the checkpoint was written by optimizer `{st['optimizer']}`, "
                              f"not `{self.name}`; resume with --optimizer {st['optimizer']}")
        tr.restore(st)
        return int(r["iteration"]), np.asarray(r["x"], float), st


def _project(x, lb, ub):
    return np.clip(x, lb, ub) if lb is not None else x


def _proj_grad(x, g, lb, ub):
    """Projected gradient (zero where a bound is active and g pushes outward)."""
    if lb is None:
        return g
    pg = g.copy()
    pg[(x <= lb) & (g > 0)] = 0.0
    pg[(x >= ub) & (g < 0)] = 0.0
    return pg


def brent_line_search(phi, f0, alpha0, max_expand=30, max_backtrack=40, xtol=1e-4):
    """Minimize φ(α) over α > 0 with Brent; φ = inf (invalid simulation) backtracks.

    Returns (α, φ(α)) or (0, f0) when no decrease is found.
    """
    a = alpha0
    fa = phi(a)
    nb = 0
    while not (np.isfinite(fa) and fa < f0) and nb < max_backtrack:
        a *= 0.25 if not np.isfinite(fa) else 0.5
        fa = phi(a)
        nb += 1
    if not (np.isfinite(fa) and fa < f0):
        return 0.0, f0
    # expand until φ rises (or becomes invalid): bracket [lo, hi] around a minimum
    lo, hi = 0.0, None
    for _ in range(max_expand):
        b = a * 2.618
        fb = phi(b)
        if not np.isfinite(fb) or fb >= fa:
            hi = b
            break
        lo, a, fa = a, b, fb
    if hi is None:
        return a, fa
    big = f0 + 1e3 * (abs(f0) + 1.0)

    def safe(s):
        v = phi(s)
        return v if np.isfinite(v) else big

    r = minimize_scalar(safe, bounds=(lo, hi), method="bounded",
                        options={"xatol": xtol * a, "maxiter": 60})
    if np.isfinite(r.fun) and r.fun < fa and r.fun < big:
        return float(r.x), float(r.fun)
    return a, fa


@dataclass
class _LineSearchMethod(_Checkpointing):
    max_iter: int = 500
    gtol: float = 1e-9
    ftol: float = 1e-13
    checkpoint: object = field(default=None, repr=False, compare=False)
    resume: dict | None = field(default=None, repr=False, compare=False)
    name = "line-search"

    def direction(self, g, g_prev, d_prev, it):
        raise NotImplementedError

    def minimize(self, fun, fun_grad, x0, bounds=None, callback=None, **_):
        t0 = time.perf_counter()
        tr, lb, ub, x, res, f, g = self._start(fun, fun_grad, x0, bounds, callback)
        if res is not None:
            it0, _, st = res
        if g is None:
            return self._invalid_start(x, tr)
        g_prev = d = None
        if res is None:
            it0 = 0
            tr.iterate(f, g)
            alpha = 1e-2 / max(np.linalg.norm(g), 1e-300)
            self._save(0, x, tr, alpha=alpha)
        else:  # the exact state after iteration it0
            tr.restore(st)
            alpha = float(st["alpha"])
            g_prev, d = st.get("g_prev"), st.get("d")
        status = Status.MAX_ITER
        it = it0
        for it in range(it0 + 1, self.max_iter + 1):
            pg = _proj_grad(x, g, lb, ub)
            if np.linalg.norm(pg, np.inf) <= self.gtol:
                status = Status.CONVERGED
                it -= 1
                break
            d = self.direction(pg, g_prev, d, it)
            if d @ pg >= 0:  # not a descent direction: restart
                d = -pg
            def phi(a, x=x, d=d):
                return tr.f(_project(x + a * d, lb, ub))
            a, fa = brent_line_search(phi, f, alpha)
            if a == 0.0:
                if d @ pg != -(pg @ pg):  # retry along steepest descent once
                    d = -pg
                    a, fa = brent_line_search(
                        lambda s, x=x, d=d: tr.f(_project(x + s * d, lb, ub)), f, alpha)
                if a == 0.0:
                    status = Status.LINE_SEARCH_FAILED
                    break
            x_new = _project(x + a * d, lb, ub)
            f_new, g_new = tr.fg(x_new)
            if g_new is None:  # cannot happen for a finite φ, but never accept it
                status = Status.LINE_SEARCH_FAILED
                break
            alpha = a * 1.5
            df = f - f_new
            g_prev, x, f, g = pg, x_new, f_new, g_new
            tr.iterate(f, g)
            self._save(it, x, tr, alpha=alpha, g_prev=g_prev, d=d)
            if df <= self.ftol * max(abs(f), 1e-300):
                status = Status.CONVERGED
                break
        return OptimizeResult(x, f, g, it, tr.nfev, tr.ngev, status,
                              status.message + tr.note(), tr.costs, tr.gnorms,
                              time.perf_counter() - t0)


@dataclass
class SteepestDescent(_LineSearchMethod):
    """d = -∇J, scaled by a Brent line minimization (the paper's basic scheme)."""

    name = "steepest"

    def direction(self, g, g_prev, d_prev, it):
        return -g


@dataclass
class NonlinearCG(_LineSearchMethod):
    """Polak-Ribière+ conjugate gradient, restarted every ``restart`` iterations or
    whenever β < 0 / the direction is not a descent direction; Brent line search."""

    restart: int = 0  # 0: restart every n iterations
    name = "cg"

    def direction(self, g, g_prev, d_prev, it):
        n = g.size
        r = self.restart or n
        if g_prev is None or d_prev is None or (it - 1) % r == 0:
            return -g
        beta = max(0.0, float(g @ (g - g_prev)) / max(float(g_prev @ g_prev), 1e-300))
        return -g + beta * d_prev


@dataclass
class LBFGSB(_Checkpointing):
    """SciPy L-BFGS-B with bounds on the adjoint gradient; invalid points are returned
    to SciPy as a large finite cost (its line search then backtracks)."""

    max_iter: int = 500
    gtol: float = 1e-9
    ftol: float = 1e-13
    maxcor: int = 20
    restarts: int = 20
    checkpoint: object = field(default=None, repr=False, compare=False)
    resume: dict | None = field(default=None, repr=False, compare=False)
    name = "lbfgsb"

    def minimize(self, fun, fun_grad, x0, bounds=None, callback=None, **_):
        t0 = time.perf_counter()
        tr = _Tracker(fun, fun_grad, callback)
        x0 = np.asarray(x0, float)
        # resuming restarts SciPy from the checkpointed iterate: its L-BFGS memory is not
        # accessible, so it is rebuilt (the steps differ slightly from an uninterrupted run)
        res = self._resumed(tr)
        nit0 = 0
        if res is not None:
            nit0, x0, st = res
        f0, g0 = tr.fg(x0)
        if g0 is None:
            return OptimizeResult(x0, np.inf, np.zeros_like(x0), 0, tr.nfev, tr.ngev,
                                  Status.INVALID_START, Status.INVALID_START.message)
        if res is None:
            tr.iterate(f0, g0)
            self._save(0, x0, tr)
        else:
            tr.restore(st)
            f0 = float(st.get("f0", f0))
        big = f0 * 1e6 + 1e6
        count = [nit0]

        def fg(x):
            v, g = tr.fg(x)
            if g is None:
                return big, -tr.best_g  # "too far": the line search backtracks
            return v, g

        def cb(xk):
            count[0] += 1
            if tr.best_x is not None:
                tr.iterate(tr.best_f, tr.best_g)
                self._save(count[0], tr.best_x, tr, f0=f0)

        sb = None if bounds is None else list(zip(*bounds, strict=True))
        sb = None if sb is None else [(None if not np.isfinite(a) else a,
                                       None if not np.isfinite(b) else b) for a, b in sb]
        lb, ub = (None, None) if bounds is None else bounds
        x_start, nit, msg, r = x0, nit0, "no iterations left", None
        for _ in range(self.restarts + 1):
            left = self.max_iter - nit
            if left <= 0:
                break
            r = minimize(fg, x_start, jac=True, method="L-BFGS-B", bounds=sb, callback=cb,
                         options={"maxiter": left, "gtol": self.gtol, "ftol": self.ftol,
                                  "maxcor": self.maxcor, "maxfun": 20 * left + 100})
            nit += int(r.nit)
            msg = str(r.message)
            if r.status != 2:  # converged or out of iterations
                break
            # abnormal line search (typically: steps into the invalid region right after
            # a (re)start): one Brent step along -g from the best point, then restart
            xb, fb, gb = tr.best_x, tr.best_f, tr.best_g
            d = -_proj_grad(xb, gb, lb, ub)
            a, fa = brent_line_search(lambda s, xb=xb, d=d: tr.f(_project(xb + s * d, lb, ub)),
                                      fb, 1e-3 / max(np.linalg.norm(d), 1e-300))
            if a == 0.0 or fb - fa <= self.ftol * abs(fb):
                break
            x_start = _project(xb + a * d, lb, ub)
            tr.fg(x_start)
        # return the best finite point seen (never an invalid one)
        x, f, g = tr.best_x, tr.best_f, tr.best_g
        if r is None:  # max_iter = 0, or resumed at the limit
            status = Status.MAX_ITER
        elif r.status == 0:
            status = Status.CONVERGED
        elif r.status == 1 or nit >= self.max_iter:
            status = Status.MAX_ITER
        elif "ABNORMAL" in msg.upper():
            status = Status.LINE_SEARCH_FAILED
        else:
            status = Status.FAILED
        return OptimizeResult(x, f, g, nit, tr.nfev, tr.ngev, status,
                              f"{status.message} (scipy: {msg}){tr.note()}", tr.costs, tr.gnorms,
                              time.perf_counter() - t0)


@dataclass
class GaussNewton(_Checkpointing):
    """Levenberg-Marquardt on the weighted residuals with their exact Jacobian.

    Needs ``residuals(z) -> (r, Jr)`` (see :meth:`IdentificationProblem` fitting); each
    step solves (JᵀJ + μ D) v = -Jᵀr with D = diag(JᵀJ), accepted only if the cost is
    finite and decreases.  Bounds are enforced by projection.

    geodesic: add the geodesic acceleration of Transtrum & Sethna (2012, "Improvements to
    the Levenberg-Marquardt algorithm for nonlinear least-squares minimization"): the
    second directional derivative r''·v·v ≈ (2/h)((r(z + h v) − r)/h − J v) from one more
    residual evaluation (``residual_vector``, a forward simulation) gives a = −(JᵀJ +
    μ D)⁻¹ Jᵀ r''vv, and the step is v + a/2 where the correction's scaled size is small,
    ‖a‖ ≤ ``geodesic_alpha``·‖v‖/2, else the plain step v.  That test is twice as strict
    as the paper's (‖a‖ ≤ α‖v‖), and the paper rejects the trial instead of falling back:
    on the Fig. 3 / experiment 4 fits the paper's rule ended at J 0.078 / 0.44, the strict
    test with rejection at 0.12 / 0.082, this one at 0.045 / 0.076 (plain LM: 0.078 /
    0.12).  It follows the curved valleys of the shift models' costs:
    ``benchmarks/bench_optimizers.py``.  Lower costs are not better models everywhere:
    fitted on an ensemble they validated worse on held-out shifts, so the identification
    default (``geodesic = "auto"``, :func:`resolve_geodesic`) takes plain steps there;
    this class's own default is the geodesic step.
    """

    max_iter: int = 100
    gtol: float = 1e-9
    ftol: float = 1e-13
    geodesic: bool = True
    geodesic_h: float = 0.1
    geodesic_alpha: float = 0.75
    checkpoint: object = field(default=None, repr=False, compare=False)
    resume: dict | None = field(default=None, repr=False, compare=False)
    name = "gauss-newton"

    def minimize(self, fun, fun_grad, x0, bounds=None, callback=None, residuals=None,
                 residual_vector=None, **_):
        """``residual_vector(z) -> r`` (optional): r alone, cheaper than ``residuals``,
        for the geodesic probe."""
        if residuals is None:
            raise ValueError("GaussNewton needs `residuals`")
        probe = residual_vector or (lambda z: residuals(z)[0])
        t0 = time.perf_counter()
        tr, lb, ub, x, res, f, g = self._start(fun, fun_grad, x0, bounds, callback)
        if res is not None:
            it0, _, st = res
        if g is None:
            return self._invalid_start(x, tr)
        if res is None:
            it0, mu = 0, 1e-3
            tr.iterate(f, g)
            self._save(0, x, tr, mu=mu, geodesic=self.geodesic)
        else:  # the damping too: the resumed run takes the same steps
            if bool(st.get("geodesic", False)) != self.geodesic:
                from shiftlab.errors import ConfigError

                was = "geodesic" if st.get("geodesic", False) else "plain (geodesic=False)"
                raise ConfigError(f"the checkpoint was written by Gauss-Newton with {was} "
                                  "steps; resume with the same `geodesic` setting")
            tr.restore(st)
            mu = float(st["mu"])
        status = Status.MAX_ITER
        it = it0
        for it in range(it0 + 1, self.max_iter + 1):
            if np.linalg.norm(_proj_grad(x, g, lb, ub), np.inf) <= self.gtol:
                status = Status.CONVERGED
                it -= 1
                break
            r, Jr = residuals(x)  # a dense Jacobian or an arrow (identify.arrow)
            H = normal_matrix(Jr)
            gr = Jr.T @ r
            hd = H.diag()
            dH = np.maximum(hd, 1e-12 * np.max(hd))
            accepted = False
            for _ in range(20):
                try:
                    step = -H.solve(mu, dH, gr)
                except np.linalg.LinAlgError:
                    mu *= 10
                    continue
                if self.geodesic:
                    if lb is not None:  # the acceleration of the step as bounded
                        step = _project(x + step, lb, ub) - x
                    tr.nfev += 1
                    a = self._acceleration(probe, x, r, Jr, H, mu, dH, step)
                    if a is not None:  # else the plain step (measured: better than
                        step = step + 0.5 * a  # rejecting it, see the class docstring)
                xn = _project(x + step, lb, ub)
                fn = tr.f(xn)
                if np.isfinite(fn) and fn < f:
                    accepted = True
                    mu = max(mu / 5, 1e-12)
                    break
                mu *= 10
            if not accepted:
                status = Status.LINE_SEARCH_FAILED
                break
            fn, gn = tr.fg(xn)
            df = f - fn
            x, f, g = xn, fn, gn
            tr.iterate(f, g)
            self._save(it, x, tr, mu=mu, geodesic=self.geodesic)
            if df <= self.ftol * max(abs(f), 1e-300):
                status = Status.CONVERGED
                break
        return OptimizeResult(x, f, g, it, tr.nfev, tr.ngev, status,
                              status.message + tr.note(), tr.costs, tr.gnorms,
                              time.perf_counter() - t0)

    def _acceleration(self, probe, x, r, Jr, H, mu, dH, v):
        """Geodesic acceleration a for the step v from ``probe(z) -> r``, or None where
        r(x + h v) is not finite or a is too large to trust (2‖a‖ > α‖v‖, scaled by D)."""
        h = self.geodesic_h
        with np.errstate(over="ignore", invalid="ignore"):
            rh = np.asarray(probe(x + h * v))
            if not np.all(np.isfinite(rh)):
                return None
            rvv = (2.0 / h) * ((rh - r) / h - Jr @ v)
            a = -H.solve(mu, dH, Jr.T @ rvv)
            d = np.sqrt(dH)
            if not 2.0 * np.linalg.norm(d * a) <= self.geodesic_alpha * np.linalg.norm(d * v):
                return None
        return a


OPTIMIZER_CLASSES = {"steepest": SteepestDescent, "cg": NonlinearCG, "lbfgsb": LBFGSB,
                     "gauss-newton": GaussNewton}


#: what ``geodesic = "auto"`` (the identification default) resolves to: geodesic steps for
#: a fit on one shift, plain Levenberg-Marquardt for an ensemble.  Measured on four plant
#: ensembles (docs/identification_results.md): on one shift the geodesic steps reach
#: much lower costs (Fig. 3's propshaft torque 71 % against 61 %); on ten shifts their
#: lower training costs validated worse on held-out shifts' speeds (the engine- and
#: turbine-speed medians 7-55 points worse in 5 of 8 comparisons, at most 2 better in
#: the other 3; the propshaft torque's 4-11 better with the capacity input).
def resolve_geodesic(geodesic, n_shifts: int) -> bool:
    """``geodesic`` (True, False or "auto") for a fit on ``n_shifts`` training shifts."""
    from shiftlab.errors import ConfigError

    if geodesic == "auto":
        return n_shifts < 2
    if isinstance(geodesic, bool):
        return geodesic
    raise ConfigError(f"`geodesic` must be true, false or \"auto\", got {geodesic!r}")


def make_optimizer(name: str, geodesic: bool = True, **kw):
    """The optimizer ``name`` with options ``kw``; ``geodesic`` applies to Gauss-Newton."""
    from shiftlab.errors import ConfigError

    if name not in OPTIMIZER_CLASSES:
        raise ConfigError(f"unknown optimizer `{name}`; choose one of "
                          f"{', '.join(OPTIMIZER_CLASSES)}")
    if name == "gauss-newton":
        kw["geodesic"] = geodesic
    return OPTIMIZER_CLASSES[name](**kw)

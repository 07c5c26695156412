"""Profile-likelihood confidence intervals (Bates & Watts profile t).

The Gauss-Newton CI of :func:`shiftlab.identify.fit` is a linearization: exact for a
cost that is quadratic in θ, too narrow or too wide where it is not.  On the canonical
torque path of ``Combined`` the profile is up to 2× flatter than the quadratic model on
one side (tests/test_canonical.py).  Here each bound is where the profile-t statistic

    τ(θ_k) = sign(θ_k − θ̂_k) · √((S(θ_k) − Ŝ) / s²),   S = 2J,  s² = Ŝ / (N − p),

reaches ± t_{N−p}(½ + level/2); S(θ_k) is the cost refitted over every other free θ and
every free q0 with θ_k held (a warm-started Gauss-Newton fit per point).  Cost: a few
fits per bound, so it is opt-in (``profile_ci``; ``[identify] profile_ci``).
"""

from __future__ import annotations

import warnings

import numpy as np

from shiftlab.errors import ConfigError


def _constrained_fit(problem, theta, q0, k_index, max_iter, geodesic=True):
    """Cost of ``problem`` refitted with θ_k held at theta[k_index]; (J, θ, q0).
    geodesic: the Gauss-Newton steps of the fit being profiled."""
    from shiftlab.identify.fit import fit
    from shiftlab.identify.optimizers import GaussNewton

    free = problem.free.copy()
    free[k_index] = False
    p = problem.with_free(free)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(p, theta0=theta, q0=q0, covariance=False, train_validated=False,
                optimizer=GaussNewton(max_iter=max_iter, geodesic=geodesic))
    return r.cost, r.theta_vector(), r.q0_array


def _bound(problem, th_hat, q_hat, j, sign, sd, J_hat, s2, target, max_steps, rtol,
           max_iter, limit, geodesic=True):
    """θ_k where |τ| = target on one side.

    Returns (bound, [(distance, τ), ...], why): why None (found), "unbounded" (τ stays
    below target out to ``limit`` linearized standard deviations: ±inf), "bound" (the
    parameter's bound reached first), "invalid" (no displaced θ simulates), "lower" (a
    refit beat the fit: it was not at a minimum; NaN), "steps" (``max_steps`` used up:
    the nearest point)."""
    edge = problem.lower[j] if sign < 0 else problem.upper[j]
    room = abs(edge - th_hat[j])  # inf without a bound
    pts = [(0.0, 0.0)]  # (distance from θ̂_k, τ)
    th, q0 = th_hat, q_hat
    d = min(target * sd, room)
    for _ in range(max_steps):
        trial = th.copy()
        trial[j] = th_hat[j] + sign * d
        J, th_new, q_new = _constrained_fit(problem, trial, q0, j, max_iter, geodesic)
        if not np.isfinite(J):  # simulation left its valid region: come back halfway
            d = 0.5 * (d + pts[-1][0])
            continue
        if 2.0 * (J_hat - J) / s2 > 0.05 * target ** 2:  # the fit was not at a minimum
            return np.nan, pts, "lower"
        tau = np.sqrt(max(2.0 * (J - J_hat), 0.0) / s2)
        pts.append((d, tau))
        th, q0 = th_new, q_new  # warm start of the next point
        if abs(tau - target) <= rtol * target:
            return th_hat[j] + sign * d, pts, None
        if tau < target and d >= room:
            return edge, pts, "bound"
        lo = max((p for p in pts if p[1] < target), key=lambda p: p[0])
        hi = [p for p in pts if p[1] > target]
        if hi:  # bracketed: secant between the nearest points on both sides
            h = min(hi, key=lambda p: p[0])
            d = lo[0] + (target - lo[1]) * (h[0] - lo[0]) / (h[1] - lo[1])
        else:  # τ ≈ c·d: scale up, at most 10× per step
            d = min(d * target / max(tau, 1e-12), 10.0 * d)
            if d > limit * sd and not np.isfinite(room):
                return sign * np.inf, pts, "unbounded"
            d = min(d, room)  # a finite bound: step to it (then "bound")
    if len(pts) == 1:
        return np.nan, pts, "invalid"
    best = min(pts[1:], key=lambda p: abs(p[1] - target))
    return th_hat[j] + sign * best[0], pts, "steps"


_WHY = {"lower": "a refit with {k} held reached a lower cost than the fit (J = {J:.6g}): "
                 "the fit is not at a minimum (status {status}); fit to convergence first",
        "invalid": "no fit with {k} displaced simulates inside the model's valid region",
        "bound": "{k}'s bound was reached before the profile crossed t: the interval ends "
                 "at the bound",
        "steps": "{k}: max_steps refits did not reach |τ - t| <= rtol·t; the bound is the "
                 "nearest point"}


def profile_names(problem, names) -> list[str]:
    """``names`` checked against the parameters a fit of ``problem`` estimates (free, and
    for a canonical torque path not among its 6 fixed entries); ConfigError naming the
    bad ones and the choices."""
    from shiftlab.identify.canonical import CANONICAL_FIXED

    model = problem.model
    canonical = CANONICAL_FIXED if problem.torque_path == "canonical" else {}
    free = [k for k, f in zip(model.param_names, problem.free, strict=True)
            if f and k not in canonical]
    bad = [k for k in names if k not in free]
    if bad:
        unknown = [k for k in bad if k not in model.param_names]
        why = ("not parameters of " + model.name) if unknown else "not free in this fit"
        raise ConfigError(f"profile_ci: {', '.join(bad)} {why}; choose from "
                          f"{', '.join(free)}")
    return list(names)


def profile_ci(problem, result, names=None, level: float = 0.95, *, max_steps: int = 8,
               rtol: float = 0.05, max_iter: int = 100, limit: float = 1e3) -> dict:
    """Profile-likelihood CIs of ``result`` (a :class:`FitResult` of ``problem``).

    names: parameters (default: every free one).  level: confidence level.  A bound is
    found to |τ − t| ≤ rtol·t within ``max_steps`` constrained fits (each ≤ ``max_iter``
    Gauss-Newton steps); ±inf when τ stays below t out to ``limit`` linearized standard
    deviations (``unbounded``; in JSON an infinite bound is null, like a NaN one).  A
    held parameter stays within its bounds.  Returns name -> {"ci": [lo, hi],
    "linearized": [lo, hi], "points": [[θ_k, τ], ...], "converged": bool, "unbounded":
    [bool, bool], "why": [lower side, upper side]: None or unbounded / bound / invalid /
    lower / steps (see ``_bound``)}, plus "message" when a bound is not a crossing of
    t: NaN when a refit beat the fit by more than 5 % of t² in τ² (it was not at a
    minimum; smaller decreases count as τ = 0) or nothing displaced simulates, the bound
    or the nearest point otherwise.

    The profile uses the fit's own cost (weights Q) with one estimated variance factor
    s², so it takes Q as the inverse noise variances up to that factor; the linearized
    CI (a sandwich covariance with per-channel noise) does not.  With ``weighting =
    "variance"`` (Q = 1/variance of each signal) that holds only roughly, so part of a
    difference between the two can be weighting, not curvature.
    """
    from scipy import stats

    model = problem.model
    names = list(result.free) if names is None else profile_names(problem, names)
    if np.any(np.asarray(problem.Rbar) != 0) and (problem.theta_ref is None
                                                 or np.ndim(problem.Rbar) == 0):
        raise ConfigError("profile_ci: this fit's R̄ prior is centred on (or scaled by) "
                          "its start θ, which every constrained refit would move; give "
                          "the problem theta_ref and a matrix Rbar to profile it")
    if not 0 < level < 1:
        raise ConfigError(f"profile_ci: level must be in (0, 1), got {level}")
    th_hat = result.theta_vector()
    q_hat = np.asarray(result.q0_array, float)
    free = np.isin(np.array(model.param_names), result.free)
    # the fit's free set (canonical form: 6 torque-path entries fixed), θ already in the
    # coordinates it was fitted in
    base = problem.with_free(free, torque_path="free")
    dof = problem.residual_dof(free)
    J_hat = float(result.cost)
    from shiftlab.identify.optimizers import resolve_geodesic

    # as the fit stepped (fit() records it; a result from before the option: plain steps)
    geodesic = resolve_geodesic((result.options or {}).get("geodesic", False),
                                problem.n_experiments)
    s2 = 2.0 * J_hat / dof
    target = float(stats.t.ppf(0.5 + level / 2, dof))
    out = {}
    for k in names:
        j = model.param_names.index(k)
        sd = result.std.get(k, np.nan)
        if not np.isfinite(sd) or sd <= 0:
            sd = 0.1 * max(abs(th_hat[j]), 1e-6)
        sides, pts, whys = [], [], []
        for sign in (-1.0, 1.0):
            b, p, why = _bound(base, th_hat, q_hat, j, sign, sd, J_hat, s2, target,
                               max_steps, rtol, max_iter, limit, geodesic)
            sides.append(float(b))
            whys.append(why)
            pts += [[float(th_hat[j] + sign * d), float(sign * t)] for d, t in p[1:]]
        entry = {"ci": [sides[0], sides[1]], "linearized": list(result.ci.get(k, ())),
                 "points": sorted(pts), "converged": all(w in (None, "unbounded")
                                                         for w in whys),
                 "unbounded": [w == "unbounded" for w in whys],
                 "why": whys}  # per side: None (found), or what ended the search
        msgs = [_WHY[w].format(k=k, J=J_hat, status=result.status) for w in dict.fromkeys(whys)
                if w in _WHY]
        if not result.success:
            msgs.append(f"the fit stopped with status {result.status}, not at a converged "
                        "minimum: the profile is approximate")
        if msgs:
            entry["message"] = "; ".join(msgs)
        out[k] = entry
    return out

"""Equation-error initial guess: eqs. (3)/(4) are linear in θ, q̇ = Φ(q, u)·θ.

Stage A (rows of measured states whose regressors involve only measured signals: both
rows of eq. 3 and the N̄p row of eq. 4): Savitzky-Golay smoothed signals and their
derivatives, Φ from ``jax.jacfwd(model.rhs, argnums=1)``, one column-scaled least-squares
solve per row over all samples of all shifts.

Stage B (the torque path Υp1, Υp2, Υp of eq. 4, where Υp1, Υp2 are not measured): the
path is a 3rd-order linear system from (Ῡf, Ῡc0, Ῡc1) to Ῡp, and its 18 entries are not
all identifiable (any similarity transform of Υp1, Υp2 that keeps Υp gives the same
output: a 6-dimensional family).  So fit the 12 coefficients of its transfer function
y''' + a2 y'' + a1 y' + a0 y = Σ_j (b2j u'' + b1j u' + b0j u) by a state-variable-filter
regression (every signal deviation from its first sample filtered by s^k/(s+λ)^3, which
needs no numerical differentiation and has zero initial conditions when a shift starts
at rest), realize it in observer form with Υp as the third state, and rescale Υp1, Υp2
so their excursions match Υp's.  If the realization is unstable or simulates badly the
nominal torque-path rows are used instead (reported in ``info``).

Stage C (refine): the torque path alone, fitted by output error (Gauss-Newton, ≤ 40
steps) on N̄p, Ῡp from stage B's rows, on the problem's own model with only those two
channels weighted (Combined's converter rows frozen at zero: eq. 4 does not see the
converter's states); this is still cheap and makes the start robust when the shifts do
not start at rest (the SVF assumption).  The TC rows stay equation-error.
"""

from __future__ import annotations

import warnings
from functools import partial

import numpy as np

from shiftlab._jax import jax
from shiftlab.device import jit_arg, jit_fast
from shiftlab.identify.problem import IdentificationProblem, smooth

TORQUE_PATH = ("propshaft_torque_1", "propshaft_torque_2", "propshaft_torque")
TORQUE_INPUTS = ("engine_torque", "offgoing_clutch", "oncoming_clutch")


@partial(jit_fast, static_argnums=0)
def _phi(model, q, theta, u):
    return jax.vmap(jax.jacfwd(model.rhs, argnums=1), in_axes=(0, None, 0))(q, theta, u)


def _regressors(model, q, theta_probe, u):
    """Φ (N, n, p) at states q (N, n), inputs u (N, n_in) (jitted: eager vmap(jacfwd)
    dispatched op by op took 0.9 s per call on the 38-θ model)."""
    return np.asarray(_phi(model, jit_arg(q), jit_arg(theta_probe), jit_arg(u)))


def _lstsq(A, b, ridge=1e-10):
    s = np.linalg.norm(A, axis=0)
    s[s == 0] = 1.0
    An = A / s
    # tiny ridge: keeps exactly collinear columns at zero instead of huge +-
    n = An.shape[1]
    Aa = np.vstack([An, np.sqrt(ridge) * np.linalg.norm(An) * np.eye(n)])
    ba = np.concatenate([b, np.zeros(n)])
    x = np.linalg.lstsq(Aa, ba, rcond=None)[0]
    return x / s


def equation_error(problem: IdentificationProblem, theta_base=None, lam: float | None = None,
                   refine: bool = True):
    """θ0 (p,) and an ``info`` dict, from one linear least-squares solve per state row.

    ``theta_base``: values for parameters that are fixed (not free) or not estimable
    here (default the model's nominal θ).  ``refine``: polish the torque path by an
    output-error fit of eq. (4) alone (its inputs are all measured; stage C below).
    """
    if getattr(problem, "nuisance", ()):  # gains = 1: the fit runs on the base model
        problem = problem.without_nuisance()
    model = problem.model
    p, n = model.n_params, model.n_states
    base = np.asarray(model.nominal_theta() if theta_base is None else theta_base, float)
    theta = base.copy()
    E, K = problem.n_experiments, problem.t.size
    dt = problem.dt
    w = problem.savgol_window
    ys = np.swapaxes(smooth(np.swapaxes(problem.y, 0, 1), w), 0, 1)
    dys = np.swapaxes(smooth(np.swapaxes(problem.y, 0, 1), w, deriv=1, dt=dt), 0, 1)
    us = problem.u
    q = np.zeros((E, K, n))
    q[..., problem.meas_idx] = ys
    info = {"stage_a_rows": [], "stage_b": None, "fallback": []}
    # detect rows depending on unmeasured states: Φ with two different fills
    qa, qb = q.copy(), q.copy()
    for i in problem.unmeas_idx:
        qa[..., i] = 0.3
        qb[..., i] = 0.7
    probe = np.ones(p)
    Pa = _regressors(model, qa.reshape(-1, n), probe, us.reshape(-1, model.n_inputs))
    Pb = _regressors(model, qb.reshape(-1, n), probe, us.reshape(-1, model.n_inputs))
    owner = np.argmax(np.abs(Pa).sum(axis=0), axis=0)  # row that each θ appears in
    hidden_rows = set()
    for r in range(n):
        if not np.allclose(Pa[:, r], Pb[:, r]) or r in problem.unmeas_idx:
            hidden_rows.add(r)
    for r in problem.meas_idx:
        if r in hidden_rows:
            continue
        cols = [j for j in range(p) if owner[j] == r and np.any(Pa[:, r, j] != 0)]
        free = [j for j in cols if problem.free[j]]
        if not free:
            continue
        mi = problem.meas_idx.index(r)
        b = dys[..., mi].reshape(-1) - Pa[:, r, :][:, [j for j in cols if not problem.free[j]]] \
            @ base[[j for j in cols if not problem.free[j]]]
        theta[free] = _lstsq(Pa[:, r, free], b)
        info["stage_a_rows"].append(model.state_names[r])
    if hidden_rows - set(problem.meas_idx) or any(r in hidden_rows for r in problem.meas_idx):
        if all(s in model.state_names for s in TORQUE_PATH) and set(
                problem.roles.unmeasured) <= set(TORQUE_PATH[:2]) and \
                "propshaft_torque" in problem.measured:
            th_b, ok, msg = _torque_path(problem, lam)
            info["stage_b"] = msg
            idx = _torque_path_param_idx(model)
            sel = [j for j in idx if problem.free[j]]
            if ok:
                theta[sel] = th_b[sel]
            else:
                info["fallback"].append("torque path: transfer-function fit unstable, "
                                        "started from the nominal rows")
            if refine and sel:
                th_r, msg_r = _refine_torque_path(problem, theta, sel)
                if th_r is not None:
                    theta = th_r
                info["stage_b_refine"] = msg_r
        else:
            info["fallback"].append("rows with unmeasured states: nominal values")
    return theta, info


def _torque_path_param_idx(model):
    """Indices (into θ) of the torque-path entries (θ21-θ38 of Combined)."""
    return sorted(_torque_path_entries(model))


def _torque_path_entries(model) -> dict[int, tuple[str, int, int]]:
    """{θ index: ("A" | "B", row, column)} of eq. (4)'s torque path (rows Υp1, Υp2, Υp;
    A columns the same states, B columns the inputs Ῡf, Ῡc0, Ῡc1).  By the paper's names
    (:mod:`shiftlab.identify.canonical`) where the model has them, whatever its input maps;
    otherwise read off the regressor structure at probe values that differ from each
    other (a model whose rows are linear in θ)."""
    from shiftlab.identify.canonical import _A, _B, has_torque_path

    if has_torque_path(model):
        idx = model.param_index
        return {idx([k])[0]: (m, a, c) for m, tab in (("A", _A), ("B", _B))
                for a, row in enumerate(tab) for c, k in enumerate(row)}
    q = np.linspace(0.2, 0.8, model.n_states)
    u = np.linspace(0.3, 0.6, model.n_inputs)
    ui = model.input_index(list(TORQUE_INPUTS))
    u[ui] = (0.93, 0.51, 0.27)  # apart from q's values
    rws = model.state_index(list(TORQUE_PATH))
    P = _regressors(model, q[None], np.ones(model.n_params), u[None])[0]
    out = {}
    for a, r in enumerate(rws):
        for j in np.flatnonzero(P[r] != 0):
            for m, vals in (("A", q[rws]), ("B", u[ui])):
                hit = np.flatnonzero(np.isclose(P[r, j], vals))
                if hit.size:
                    out[int(j)] = (m, a, int(hit[0]))
    return out


def _svf(x, t, lam, k):
    """x filtered by s^k/(s+λ)^3 from zero state (x: (K,))."""
    num = np.zeros(k + 1)
    num[0] = 1.0
    den = np.poly([-lam] * 3)
    from scipy import signal as sps  # lazy: importing scipy.signal takes 0.7 s

    _, yout, _ = sps.lsim((num, den), x, t, interp=True)
    return yout


def _torque_inputs(problem: IdentificationProblem, e: int) -> np.ndarray:
    """(N, 3) the torque path's inputs (Ῡf, Ῡc0, Ῡc1) of shift ``e`` as eq. (4) takes them."""
    return _as_eq4(problem, problem.u[e][:, problem.model.input_index(list(TORQUE_INPUTS))])


def _as_eq4(problem: IdentificationProblem, u: np.ndarray) -> np.ndarray:
    """(N, 3) inputs (Ῡf, Ῡc0, Ῡc1) through Combined's off-going map
    (``Combined.clutch_inputs``) where the model has one."""
    to_eq4 = getattr(problem.base_model, "clutch_inputs", None)
    if to_eq4 is None:
        return u
    c0, c1 = to_eq4(u[:, 0], u[:, 1], u[:, 2])
    return np.column_stack([u[:, 0], np.asarray(c0), np.asarray(c1)])


def _torque_path(problem: IdentificationProblem, lam=None):
    """θ with the torque-path rows from a state-variable-filter transfer-function fit."""
    from scipy import signal as sps

    model = problem.model
    t = problem.t - problem.t[0]
    lam = 40.0 if lam is None else float(lam)
    yi = problem.measured.index("propshaft_torque")
    rows, rhs = [], []
    skip = max(1, int(round(0.02 / problem.dt)))
    for e in range(problem.n_experiments):
        y = problem.y[e, :, yi] - problem.y[e, 0, yi]
        us = _torque_inputs(problem, e)
        us = us - us[0]
        fy = [_svf(y, t, lam, k) for k in range(4)]
        fu = [[_svf(us[:, j], t, lam, k) for k in range(3)] for j in range(3)]
        # y''' = -a2 y'' - a1 y' - a0 y + Σ b_kj u^(k)
        A = np.column_stack([-fy[2], -fy[1], -fy[0]]
                            + [fu[j][k] for j in range(3) for k in (2, 1, 0)])
        rows.append(A[skip:])
        rhs.append(fy[3][skip:])
    A, b = np.vstack(rows), np.concatenate(rhs)
    x = _lstsq(A, b)
    a2, a1, a0 = x[:3]
    bb = x[3:].reshape(3, 3)  # (input j, derivative order 2,1,0)
    b2, b1, b0 = bb[:, 0], bb[:, 1], bb[:, 2]
    Ac = np.array([[0.0, 0.0, -a0], [1.0, 0.0, -a1], [0.0, 1.0, -a2]])
    Bc = np.vstack([b0, b1, b2])  # rows: x1, x2, x3 = Υp
    eig = np.linalg.eigvals(Ac)
    if not np.all(np.isfinite(eig)) or np.max(eig.real) >= 0:
        return None, False, f"transfer-function fit unstable (poles {np.round(eig, 2)})"
    # rescale x1, x2 to Υp-like excursions: simulate the realization on the data
    xs = []
    for e in range(problem.n_experiments):
        us = _torque_inputs(problem, e)
        us = us - us[0]
        sysd = sps.StateSpace(Ac, Bc, np.eye(3), np.zeros((3, 3)))
        _, _, xx = sps.lsim(sysd, us, t, interp=True)
        xs.append(xx)
    xs = np.vstack(xs)
    amp = np.std(xs, axis=0)
    amp[amp == 0] = 1.0
    T = np.diag([amp[2] / amp[0], amp[2] / amp[1], 1.0])  # x' = T x
    Ti = np.linalg.inv(T)
    A2, B2 = T @ Ac @ Ti, T @ Bc
    theta = np.asarray(model.nominal_theta(), float).copy()
    for j, (m, a, c) in _torque_path_entries(model).items():  # A2, B2 into θ
        theta[j] = (A2 if m == "A" else B2)[a, c]
    return theta, True, (f"3rd-order transfer-function fit, λ = {lam:g} 1/s, poles "
                         f"{', '.join(f'{z:.3g}' for z in eig)}")


#: the channels eq. (4) predicts (the only ones the torque-path refit weights)
_EQ4_CHANNELS = ("propshaft_speed", "propshaft_torque")
#: Combined's converter rows (eq. 3), frozen at zero in the refit: its converter states
#: then stay at their start values (eq. 4 does not see them) and cannot diverge
_FROZEN_ROWS = tuple(f"theta{i}" for i in range(1, 19))


def _refine_torque_path(problem: IdentificationProblem, theta, sel):
    """Output-error fit of eq. (4) alone on the problem's shifts; θ with new rows.

    Fitted on the problem's own model, weighting only the propshaft channels, with the
    converter rows of Combined frozen at zero (eq. 4 does not see the converter's
    states, which then stay at their start values and cannot diverge): with the default
    nuisance and stability settings the sub-fit runs the compiled programs of the outer
    fit (a separate Transmission problem compiled its own: about 1 s of a cold Combined
    fit).  Other models keep their rows and constrain only the linear blocks.
    """
    from shiftlab.identify.canonical import torque_path_names
    from shiftlab.identify.fit import fit
    from shiftlab.identify.optimizers import GaussNewton
    from shiftlab.identify.problem import IdentificationProblem as IP
    from shiftlab.models import Combined

    model = problem.base_model
    names = [problem.model.param_names[j] for j in sel]
    if not set(names) <= set(torque_path_names()):
        return None, "skipped (parameters are not eq. (4)'s torque path)"
    # canonical (no flat directions) only when every torque-path entry is free, so that
    # copying the free entries back gives the same model
    all_free = set(torque_path_names()) <= set(names)
    frozen = isinstance(model, Combined)
    stability = ("none" if problem.stability_mode == "none" else
                 problem.stability_mode if frozen else "linear")
    sub = IP(model, problem.experiments, measured=problem.measured, scales=problem.scales,
             weights={c: 0.0 for c in problem.measured if c not in _EQ4_CHANNELS},
             free=names, substeps=problem.substeps, savgol_window=problem.savgol_window,
             input_delay_s=problem.input_delay_s, torque_path="canonical" if all_free
             else "free", stability=stability, stability_margin=problem.stability_margin,
             stability_points=problem.stability_points, estimate_q0=problem.estimate_q0)
    th_t = np.array(theta, float).copy()
    if frozen:
        th_t[np.isin(np.array(model.param_names), _FROZEN_ROWS)] = 0.0
    try:
        with warnings.catch_warnings():  # the outer fit reports on the final θ
            warnings.simplefilter("ignore")
            # plain LM: the start it gives was measured; with the geodesic steps the
            # Fig. 3 fit went from it to a worse minimum (J 0.082 against 0.045)
            r = fit(sub, theta0=th_t, optimizer=GaussNewton(max_iter=40, geodesic=False),
                    covariance=False, train_validated=False)
    except Exception as e:  # noqa: BLE001 - the start stays usable without refinement
        return None, f"failed ({type(e).__name__}: {e})"
    if not np.isfinite(r.cost) or r.cost > r.cost_start:
        return None, "no improvement"
    out = np.array(theta, float).copy()
    for j, k in zip(sel, names, strict=True):
        out[j] = r.theta[k]
    fits = list(r.fit["train"].values())
    mean_fit = np.mean([f["propshaft_torque"] for f in fits])
    return out, (f"eq. (4) output-error fit: J {r.cost_start:.3g} -> {r.cost:.3g}, "
                 f"mean propshaft-torque fit {mean_fit:.1f} %")

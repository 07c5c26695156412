"""Per-shift nuisance parameters: an input gain per shift (the ECU engine-torque bias).

The plant's engine-torque channel is the ECU's *estimate*, off by a per-shift gain
(plant.md: σ = 5 %).  Eq. (3) can only absorb a bias that is common to all shifts, so
one biased shift pulls θ and a held-out shift with its own bias cannot validate.  Here
each shift ``e`` gets a gain g_e on the chosen inputs (default ``engine_torque``),
carried as a constant extra state of the model (``<input>_gain``, dg/dt = 0), so the
existing per-shift q0 machinery estimates it (forward-mode Jacobian, Gauss-Newton) and
θ stays shared.

Identifiability.  Scaling every g_e by c and the θ that multiply the input (θ8, θ9,
θ17, θ18 for eq. 3) by 1/c leaves every output unchanged, so the mean of log g is not
identifiable from the data.  The prior ½·w/E·Σ_e (log g_e / σ)² (w =
``nuisance_weight``, σ = ``nuisance_sigma``) is symmetric in log g, so along that flat
direction its minimum is exactly Σ_e log g_e = 0: the training gains are normalized to
a geometric mean of 1 and θ keeps the ensemble's average torque scale.

Validation protocol ("nuisance calibrated on the pre-command window only").  A new
shift's gain is estimated *only* from its samples before the shift command (t < 0, the
0.3 s pre-shift window of a plant shift): with θ fixed, the pre-window is simulated
from its first sample and log g minimized over the same weighted output error plus the
same prior (Newton iterations to convergence, :func:`pre_window_gains`; training
follows the same function with ``nuisance_fit = "pre_window"``).  Then the whole shift
is simulated from its first samples with that gain.  No sample at t ≥ 0 is used.  The
plain first-sample validation (g = 1) is reported next to it
(``fit["validate_plain"]``).
"""

from __future__ import annotations

import functools

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.device import jit_arg
from shiftlab.integrate import forward_states, make_step
from shiftlab.models.base import Model

PROTOCOL = ("training: gains estimated jointly with θ (prior on log g, Σ log g = 0); "
            "validation: gain calibrated on the pre-command window only (t < 0), then "
            "the whole shift simulated from its first samples")
PROTOCOL_PRE_WINDOW = ("training and validation alike: each shift's gain calibrated on its "
                       "pre-command window only (t < 0) at the current θ, then the whole "
                       "shift simulated from its first samples")

#: default per-shift nuisance inputs and the prior σ of their log-gain (plant.md: 5 %)
DEFAULT_NUISANCE = ("engine_torque",)
NUISANCE_SIGMA = 0.05
#: how training sets the gains: "joint" (estimated with θ under the prior) or
#: "pre_window" (calibrated on each shift's pre-command window at every θ, as validation)
NUISANCE_FITS = ("joint", "pre_window")


class InputGainModel(Model):
    """``base`` with inputs ``gains`` multiplied by per-shift gains held as extra states.

    Same name, inputs and parameters as ``base``; states = base states + ``<input>_gain``.
    """

    def __init__(self, base: Model, gains=DEFAULT_NUISANCE):
        self.base = base
        self.gain_inputs = tuple(gains)
        base.input_index(list(self.gain_inputs))  # names check
        self.name = base.name
        self.state_names = tuple(base.state_names) + tuple(f"{i}_gain"
                                                           for i in self.gain_inputs)
        self.input_names = tuple(base.input_names)
        self.param_names = tuple(base.param_names)
        self.state_units = tuple(getattr(base, "state_units", ())) + ("1",) * len(gains)
        self.input_units = tuple(getattr(base, "input_units", ()))
        self._gi = tuple(base.input_index(list(self.gain_inputs)))

    @property
    def n_base(self) -> int:
        return len(self.base.state_names)

    @property
    def gain_state_idx(self) -> list[int]:
        return list(range(self.n_base, self.n_states))

    def rhs(self, q, theta, u):
        nb = self.n_base
        g = q[nb:]
        gain_of = {j: k for k, j in enumerate(self._gi)}  # no scatter: plain products
        u2 = jnp.stack([u[j] * g[gain_of[j]] if j in gain_of else u[j]
                        for j in range(u.shape[0])])
        dq = self.base.rhs(q[:nb], theta, u2)
        return jnp.concatenate([dq, jnp.zeros_like(g)])

    def valid(self, q):
        return self.base.valid(q[..., : self.n_base]) & jnp.all(q[..., self.n_base:] > 0,
                                                                 axis=-1)

    def nominal_theta(self) -> np.ndarray:
        return self.base.nominal_theta()

    def _static_key(self):
        return (type(self.base), self.base._static_key(), self.gain_inputs)

    def __eq__(self, other):
        return type(self) is type(other) and self._static_key() == other._static_key()

    def __hash__(self):
        return hash((type(self), self._static_key()))

    def __repr__(self) -> str:
        return f"InputGainModel({self.base!r}, gains={self.gain_inputs})"


def base_model(model):
    """The model without nuisance states."""
    return model.base if isinstance(model, InputGainModel) else model


def gain_prior(log_g, weight: float, sigma: float, n_shifts: int):
    """(value, d value / d log g) of ½·w/E·Σ (log g / σ)²."""
    c = weight / max(n_shifts, 1) / sigma ** 2
    return 0.5 * c * float(np.sum(log_g ** 2)), c * log_g


#: pre-window calibration: Newton steps on log g (a Gauss-Newton step where the Hessian
#: is not positive definite), each at most PRE_WINDOW_MAX_STEP, until a step is below
#: PRE_WINDOW_TOL (quadratic convergence: 5-12 steps on plant shifts) or ``iters`` steps
PRE_WINDOW_TOL = 1e-12
PRE_WINDOW_MAX_STEP = 0.25
#: step in log g of the central differences of the gradient that make the Newton
#: Hessian (first-order programs only: the in-loop second-order AD tripled the compile)
HESSIAN_STEP = 1e-5
#: a calibration counts as converged when its last step is below this
PRE_WINDOW_CONVERGED = 1e-8


def _window_gradient(model, substeps, meas_idx):
    """F(η, θ, q0, u, y, h, sw, c) = ∇_η of ½‖sw·(ŷ − y)‖² + ½·c·‖η‖² over a window
    (η = log g; ŷ simulated from q0 with the gains set) and the residuals' Jacobian."""
    gi = jnp.asarray(model.gain_state_idx)
    meas = jnp.asarray(meas_idx)
    step = make_step(model.rhs, substeps)

    def resid(eta, theta, q, u, y, h, sw):
        qq = q.at[gi].set(jnp.exp(eta))
        yh = forward_states(step, theta, qq[None], u[None], h)[0][:, meas]
        return ((yh - y) * sw).ravel()

    def with_value(eta, *args):
        r = resid(eta, *args)
        return r, r

    def F(eta, theta, q, u, y, h, sw, c):  # one simulation for r and J
        J, r = jax.jacfwd(with_value, has_aux=True)(eta, theta, q, u, y, h, sw)
        return J.T @ r + c * eta, J

    return F


@functools.lru_cache(maxsize=16)
def pre_window_program(model: InputGainModel, substeps: int, meas_idx: tuple):
    """jit (θ, q0 (n,), u (K, n_in), y (K, m), h (K-1,), sw (m,), c, iters) -> (log g
    (n_g,), last step, steps) of one shift.

    Minimizes ½‖sw·(ŷ − y)‖² + ½·c·‖log g‖² over the window's K samples (ŷ simulated
    from q0 with the gains set, their entries of q0 ignored) by Newton steps from log g =
    0 (the Hessian by central differences of the gradient: a first-order program).
    """
    F = _window_gradient(model, substeps, meas_idx)
    ng = len(model.gain_state_idx)

    def one(theta, q, u, y, h, sw, c, iters):
        eye = jnp.eye(ng, dtype=q.dtype)

        def newton(state):
            k, eta, _ = state
            pts = eta + jnp.concatenate([jnp.zeros((1, ng)), HESSIAN_STEP * eye,
                                         -HESSIAN_STEP * eye])  # one batched program
            gs, Js = jax.vmap(lambda e: F(e, theta, q, u, y, h, sw, c))(pts)
            g, J = gs[0], Js[0]
            A = ((gs[1:ng + 1] - gs[ng + 1:]) / (2 * HESSIAN_STEP)).T  # central differences
            H_gn = J.T @ J + c * eye
            if ng == 1:  # the usual single gain: scalars, no LAPACK call to compile
                d = -g / jnp.where(A[0, 0] > 0, A[0, 0], H_gn[0, 0])
            else:
                pd = jnp.all(jnp.linalg.eigvalsh(0.5 * (A + A.T)) > 0)
                d = -jnp.linalg.solve(jnp.where(pd, A, H_gn), g)
            d = jnp.clip(d, -PRE_WINDOW_MAX_STEP, PRE_WINDOW_MAX_STEP)
            return k + 1, eta + d, jnp.max(jnp.abs(d))

        k, eta, last = jax.lax.while_loop(
            lambda s: (s[0] < iters) & (s[2] > PRE_WINDOW_TOL), newton,
            (0, jnp.zeros(ng, q.dtype), jnp.asarray(jnp.inf, q.dtype)))
        return eta, last, k

    return jax.jit(one)  # one shift: a validation set of any size reuses the program


@functools.lru_cache(maxsize=16)
def pre_window_derivative_program(model: InputGainModel, substeps: int, meas_idx: tuple):
    """jit (θ, q0, u, y, h, sw, c, log g) -> (∂ log g/∂θ (n_g, p), ∂ log g/∂q0 (n_g, n)) at
    a calibrated log g: the implicit function theorem, ∂η/∂x = −(∂F/∂η)⁻¹ ∂F/∂x with F
    the window cost's gradient in η (x = θ, q0): the minimizer's exact derivative (to
    the calibration's convergence).  Compiled only where training follows the gains."""
    F = _window_gradient(model, substeps, meas_idx)

    def der(theta, q, u, y, h, sw, c, eta):
        A, B_th, B_q = jax.jacfwd(lambda e, t_, q_: F(e, t_, q_, u, y, h, sw, c)[0],
                                  argnums=(0, 1, 2))(eta, theta, q)
        return -jnp.linalg.solve(A, B_th), -jnp.linalg.solve(A, B_q)

    return jax.jit(der)


def pre_window_gains(model: InputGainModel, theta, q0, t, u, y, Qdiag, *,
                     t_end: float = 0.0, weight: float = 1e-3, sigma: float = NUISANCE_SIGMA,
                     n_train: int = 1, substeps: int = 1, meas_idx=None, iters: int = 40,
                     failed: str = "one", derivatives: bool = True):
    """Gains of shifts calibrated on their samples with t < ``t_end`` only: (g (E, n_g),
    ∂g/∂θ (E, n_g, p), ∂g/∂q0 (E, n_g, n), info per shift).

    q0 (E, n): start states (gain entries ignored); t (K,); u (E, K, n_in); y (E, K, m)
    measured outputs; ``Qdiag`` (m,) the training problem's channel weights.  Minimizes
    ½ Σ_{t_k < t_end} h·(ŷ − y)ᵀQ(ŷ − y) + the training prior ½·w/n_train·(log g/σ)² over
    log g with θ fixed (:func:`pre_window_program`; the derivatives by
    :func:`pre_window_derivative_program`, zeros with ``derivatives=False``).  A window
    of fewer than 3 samples gives g = 1 (zero derivative); a calibration that does not
    converge or whose window simulates non-finite gives g = 1 (``failed = "one"``,
    validation) or NaN (``"nan"``, training: the trial point is then rejected); ``info``
    says which.
    """
    q0 = np.asarray(q0, float)
    E, n = q0.shape
    ng, p = len(model.gain_state_idx), len(model.param_names)
    K = int(np.sum(np.asarray(t) < t_end))
    g, dth, dq = np.ones((E, ng)), np.zeros((E, ng, p)), np.zeros((E, ng, n))
    if K < 3:
        return g, dth, dq, [{"samples": K, "note": "pre-window too short; gain = 1"}
                            for _ in range(E)]
    h = np.diff(np.asarray(t, float)[:K])
    sw = np.sqrt(np.asarray(Qdiag, float) * float(np.median(np.diff(t))))
    c = float(weight / max(n_train, 1) / sigma ** 2)
    key = (model, int(substeps), tuple(int(i) for i in meas_idx))
    prog = pre_window_program(*key)
    theta, h, sw, u, y = jit_arg(theta), jit_arg(h), jit_arg(sw), np.asarray(u), np.asarray(y)
    infos = []
    for e in range(E):
        args = (theta, jit_arg(q0[e]), jit_arg(u[e, :K]), jit_arg(y[e, :K]), h, sw, c)
        eta, last, k = (np.asarray(o) for o in prog(*args, int(iters)))
        ok = bool(float(last) <= PRE_WINDOW_CONVERGED and np.isfinite(eta).all())
        if ok and derivatives:
            a, b = (np.asarray(o) for o in pre_window_derivative_program(*key)(
                *args, jit_arg(eta)))
            ok = bool(np.isfinite(a).all() and np.isfinite(b).all())
        info = {"samples": K, "iterations": int(k), "last_step": float(last)}
        if ok:
            g[e] = np.exp(eta)
            if derivatives:
                dth[e], dq[e] = g[e][:, None] * a, g[e][:, None] * b
        else:
            g[e] = np.nan if failed == "nan" else 1.0
            info["note"] = ("calibration did not converge or the window simulates "
                            f"non-finite; gain = {'NaN' if failed == 'nan' else 1}")
        infos.append(info)
    return g, dth, dq, infos


def calibrate_pre_window(model: InputGainModel, theta, q0, t, u, y, Qdiag, *,
                         t_end: float = 0.0, weight: float = 1e-3,
                         sigma: float = NUISANCE_SIGMA, n_train: int = 1,
                         substeps: int = 1, meas_idx=None, iters: int = 40):
    """(gains (E, n_g), info per shift) of :func:`pre_window_gains` (same arguments): the
    validation protocol's calibration of held-out shifts."""
    g, _, _, info = pre_window_gains(model, theta, q0, t, u, y, Qdiag, t_end=t_end,
                                     weight=weight, sigma=sigma, n_train=n_train,
                                     substeps=substeps, meas_idx=meas_idx, iters=iters,
                                     derivatives=False)
    return g, info

"""Stability of an identified model: a Routh-Hurwitz penalty on its Jacobian blocks.

An output-error fit on a few shifts can buy a better fit with an unstable model.  The
38-θ fit of eqs. (3)&(4) on one plant shift had a torque-path mode at +4.9 1/s and
converter modes up to +11.9 1/s at the data's states: it matched its training shift,
then diverged on every other shift and under optimized controls.  The plant it stands
for is stable.

The penalty keeps the model's linearization ∂f/∂q Hurwitz (every eigenvalue with real
part < −margin) at the states the data visit.  For each block of states (the model's
``stability_blocks``; eq. (4) is block-triangular, so its blocks give the exact
spectrum), at points of every training shift (the smoothed measured states, the
unmeasured ones at a fallback value - their measured namesake or 0 -, the measured
inputs) the matrix
B = (A + margin·I)/ω (ω = ``rate_scale``, making the conditions dimensionless) must
satisfy the Liénard-Chipart conditions of its characteristic polynomial
sⁿ + a1 sⁿ⁻¹ + … + an: every a_k > 0 and the Hurwitz determinants Δ_{n-1}, Δ_{n-3}, …
> 0 (necessary and sufficient, and polynomial - hence smooth - in θ, unlike the
eigenvalues, whose derivative breaks where a complex pair turns real).  Each violated
condition c < ε adds the residual √(w/N)·(ε − c) (N: number of points), so the penalty
½·w/N·Σ (ε − c)₊² is zero on the stable side and enters Gauss-Newton as residual rows.
"""

from __future__ import annotations

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.device import jit_arg, jit_fast, to_device

#: default penalty weight (J is ≈ ½·mean normalized squared error, 0.01-0.1 at a fit).
#: Measured on the 38-θ fits of plant shifts: stiffer (1e6, or ω = 1) from an unstable
#: start stalls the fit far from the data (engine-speed fit 83 % instead of 92 % on one
#: shift, 30-50 % instead of 86 % on ten); 1e3 leaves modes within ~0.1 1/s of the bound
STABILITY_WEIGHT = 1e3
#: rate scale ω [1/s] that makes the polynomial coefficients dimensionless
RATE_SCALE = 10.0
#: the conditions must exceed this (dimensionless), not just 0
EPSILON = 1e-4
#: a block counts as unstable (warning) above this largest Re λ [1/s]: +0.1 1/s grows
#: a deviation by 13 % over a 1.2 s shift
UNSTABLE_TOL = 0.1


def char_poly(B):
    """Coefficients (a1 … an) of det(sI − B) = sⁿ + a1 sⁿ⁻¹ + … + an (Faddeev-LeVerrier)."""
    n = B.shape[0]
    eye = jnp.eye(n, dtype=B.dtype)
    M = jnp.zeros_like(B)
    c = jnp.ones((), B.dtype)
    out = []
    for k in range(1, n + 1):
        M = B @ M + c * eye
        c = -jnp.trace(B @ M) / k
        out.append(c)
    return jnp.stack(out)


def hurwitz_conditions(B):
    """Liénard-Chipart conditions of B's characteristic polynomial, all > 0 iff Hurwitz."""
    a = char_poly(B)
    n = a.shape[0]
    conds = [a[k] for k in range(n)]
    if n >= 3:
        coef = jnp.concatenate([jnp.ones(1, a.dtype), a])  # a0 = 1, a1..an

        def at(k):
            return coef[k] if 0 <= k <= n else jnp.zeros((), a.dtype)

        H = jnp.stack([jnp.stack([at(2 * (j + 1) - (i + 1)) for j in range(n)])
                       for i in range(n)])
        for k in range(n - 1, 1, -2):
            conds.append(jnp.linalg.det(H[:k, :k]))
    return jnp.stack(conds)


def model_blocks(model) -> list[list[int]]:
    """State-index blocks whose spectra make up the model's (default: all states)."""
    blocks = getattr(model, "stability_blocks", None)
    if not blocks:
        return [list(range(model.n_states))]
    return [model.state_index(list(b)) for b in blocks]


_POINT_JACOBIANS: dict = {}


def point_jacobians(model):
    """Jitted (states (N, n), θ, inputs (N, m)) -> ∂f/∂q (N, n, n) at each point.

    One compile per model, shared by :func:`linear_blocks` and the stability report (run
    eagerly, the same vmap of jacfwd dispatched some 30 small XLA programs, ≈ 1 s).
    """
    if model not in _POINT_JACOBIANS:
        _POINT_JACOBIANS[model] = jit_fast(jax.vmap(jax.jacfwd(model.rhs), in_axes=(0, None, 0)))
    return _POINT_JACOBIANS[model]


def linear_blocks(model, states, inputs, blocks=None) -> list[list[int]]:
    """The blocks whose Jacobian does not depend on the state (linear dynamics).

    For those, Hurwitz is exactly stability.  For a nonlinear block (the converter of
    eq. 3) a local linearization may be unstable at some states of a trajectory that
    stays bounded; on plant data constraining it cost validation fit (see the note in
    :class:`shiftlab.identify.IdentificationProblem`).  Probed at two parameter vectors.
    """
    blocks = model_blocks(model) if blocks is None else blocks
    q = to_device(states)
    u = to_device(inputs)
    rng = np.random.default_rng(0)
    out = []
    jac = point_jacobians(model)
    As = [np.asarray(jac(q, jit_arg(th), u)) for th in
          (np.ones(model.n_params), 1.0 + rng.random(model.n_params))]
    for b in blocks:
        if all(np.allclose(A[:, b][:, :, b], A[:1, b][:, :, b], rtol=1e-12, atol=1e-12)
               for A in As):
            out.append(b)
    return out


_PENALTY_PROGRAMS: dict = {}


def _penalty_programs(model, blocks, margin, rate_scale, eps):
    """Jitted (residuals, (residuals, Jacobian)) of (θ, states, inputs, √w/N)
    for one model, block set, margin and scale: a new penalty of the same kind (the
    equation-error start's inner fit builds one per fit) reuses the compiled programs."""

    def conditions(theta, states, inputs):  # (N, n_conditions)
        def one(q, u):
            A = jax.jacfwd(model.rhs)(q, theta, u)
            cs = []
            for b in blocks:
                Ab = A[jnp.ix_(jnp.array(b), jnp.array(b))]
                cs.append(hurwitz_conditions((Ab + margin * jnp.eye(len(b))) / rate_scale))
            return jnp.concatenate(cs)

        return jax.vmap(one)(states, inputs)

    def residuals(theta, states, inputs, sw):
        return (sw * jnp.maximum(eps - conditions(theta, states, inputs), 0.0)).reshape(-1)

    def with_aux(theta, states, inputs, sw):
        r = residuals(theta, states, inputs, sw)
        return r, r

    jac = jax.jacfwd(with_aux, has_aux=True)

    def res_and_jac(theta, states, inputs, sw):
        Jr, r = jac(theta, states, inputs, sw)
        return r, Jr

    return jit_fast(residuals), jit_fast(res_and_jac)


class StabilityPenalty:
    """½·w/N·Σ (ε − c)₊² over the Hurwitz conditions c of the Jacobian blocks at points.

    model: the base model (its ``rhs``).  states (N, n), inputs (N, m): the points.
    margin [1/s]: required decay rate (eigenvalues with Re λ < −margin).  blocks: state
    index lists to constrain (default: the model's ``stability_blocks``).
    """

    def __init__(self, model, states, inputs, *, blocks=None,
                 weight: float = STABILITY_WEIGHT,
                 margin: float = 0.0, rate_scale: float = RATE_SCALE,
                 epsilon: float = EPSILON):
        self.model = model
        self.states = to_device(states)
        self.inputs = to_device(inputs)
        self.weight, self.margin = float(weight), float(margin)
        self.rate_scale, self.epsilon = float(rate_scale), float(epsilon)
        self.blocks = model_blocks(model) if blocks is None else [list(b) for b in blocks]
        n_pts = self.states.shape[0]
        self._sw = float(np.sqrt(self.weight / max(n_pts, 1)))
        key = (model, tuple(tuple(b) for b in self.blocks), self.margin, self.rate_scale,
               self.epsilon)
        if key not in _PENALTY_PROGRAMS:  # shared by every penalty of this shape
            _PENALTY_PROGRAMS[key] = _penalty_programs(*key)
        self._res, self._res_and_jac = _PENALTY_PROGRAMS[key]
        self._point_jac = point_jacobians(model)

    def precompile(self, rows: bool = False, after=()):
        """Start compiling :meth:`residuals`' program (``rows``: :meth:`residual_rows`')
        on a compile thread (:meth:`shiftlab.device.Program.precompile`)."""
        program = self._res if rows else self._res_and_jac
        return program.precompile(np.zeros(self.model.n_params), self.states, self.inputs,
                                  self._sw, after=after)

    def residuals(self, theta):
        """(r, ∂r/∂θ): residual rows (½‖r‖² is the penalty) and their Jacobian."""
        th = jit_arg(theta)
        r, Jr = self._res_and_jac(th, self.states, self.inputs, self._sw)
        return np.asarray(r), np.asarray(Jr)

    def residual_rows(self, theta) -> np.ndarray:
        """The residual rows r alone (½‖r‖² is the penalty)."""
        return np.asarray(self._res(jit_arg(theta), self.states, self.inputs, self._sw))

    def value(self, theta) -> float:
        r = self.residual_rows(theta)
        return 0.5 * float(r @ r)

    def value_and_grad(self, theta):
        r, Jr = self.residuals(theta)
        return 0.5 * float(r @ r), Jr.T @ r

    def max_real_eigs(self, theta) -> list[float]:
        """Largest real part [1/s] of each block's eigenvalues over the points."""
        A = np.asarray(self._point_jac(self.states, jit_arg(theta),
                                       self.inputs))
        out = []
        for b in self.blocks:
            Ab = A[:, b][:, :, b]
            out.append(float(np.max(np.linalg.eigvals(Ab).real)))
        return out

    def report(self, theta) -> dict:
        """JSON-ready summary: per block its states and largest Re λ [1/s] (spectra
        only: a diagnostic of an unconstrained fit compiles no penalty)."""
        names = self.model.state_names
        eig = self.max_real_eigs(theta)
        return {"weight": self.weight, "margin_1_s": self.margin,
                "points": int(self.states.shape[0]),
                "blocks": [{"states": [names[i] for i in b], "max_real_eig_1_s": e}
                           for b, e in zip(self.blocks, eig, strict=True)]}

"""The identification problem: a model, an ensemble of shifts, weights, masks and bounds.

Channel roles: every model input is a data channel (``engine_torque``, clutch torques,
and for eq. (3) the propshaft torque φ and the propshaft speed ψ, a disturbance); the
measured outputs are the model states that are data channels; the others (Υp1, Υp2 of
eq. 4) are unmeasured.  All shifts share one time grid (same sample count and step).

Optimization variables are normalized: z = θ_free / s_θ (s_θ = |θ0|, floored at 5 % of
the median |θ0|) followed by the free initial states (q0 - q0_start) / s_q.

Initial states of a shift (the "first-sample rule", used for the start of training and
for validation): measured states = the Savitzky-Golay smoothed first sample; unmeasured
states = quasi-steady, i.e. solve ∂q_u/∂t = 0 for q_u at the first sample with the
measured states and inputs held (one Newton step; exact for eq. 4, which is linear in
Υp1, Υp2); if that system is singular or the result not finite, q_u = Υp.
``estimate_q0="rule"`` trains with this same rule at every θ (differentiated through,
:meth:`IdentificationProblem.rule_states`), so training and validation start a shift
the same way.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.adjoint import OutputErrorCost
from shiftlab.data import Experiment, Scales
from shiftlab.data.experiment import SIGNAL_SOURCES, common_start
from shiftlab.device import jit_arg, jit_fast, to_device
from shiftlab.errors import ConfigError, DataError, suggest
from shiftlab.identify.nuisance import (
    DEFAULT_NUISANCE,
    NUISANCE_FITS,
    NUISANCE_SIGMA,
    InputGainModel,
    base_model,
    gain_prior,
)
from shiftlab.identify.stability import STABILITY_WEIGHT, StabilityPenalty, linear_blocks
from shiftlab.integrate import make_step

#: model inputs that are exogenous disturbances (ψ) rather than controls (φ)
DISTURBANCES = ("propshaft_speed",)


def smooth(y, window: int = 11, polyorder: int = 3, deriv: int = 0, dt: float = 1.0):
    """Savitzky-Golay smoothing (or derivative) along axis 0 of (K, ...) arrays."""
    w = min(int(window), (y.shape[0] // 2) * 2 - 1)
    from scipy.signal import savgol_filter  # lazy: importing scipy.signal takes 0.7 s

    return savgol_filter(y, w, min(polyorder, w - 1), deriv=deriv, delta=dt, axis=0,
                         mode="interp")


@dataclass
class Roles:
    """Which channel plays which part: controls φ, disturbances ψ, measured, unmeasured."""

    controls: list[str]
    disturbances: list[str]
    measured: list[str]
    unmeasured: list[str]

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def constant_inputs(u, names, shifts) -> list[str]:
    """A note per model input that does not change at all over a shift (a stale CAN
    frame, a dead sensor, a channel logged as 0): fitted without complaint, θ's terms in
    it then trade against the constant ones.  ``u`` (E, K, n_in)."""
    u = np.asarray(u, float)
    flat = np.ptp(u, axis=1) <= 1e-12 * (np.max(np.abs(u), axis=1) + 1.0)  # (E, n_in)
    out = []
    for j, name in enumerate(names):
        hit = [s for s, f in zip(shifts, flat[:, j], strict=True) if f]
        if hit:
            out.append(f"input `{name}` is constant over {', '.join(hit[:4])}"
                       f"{' ...' if len(hit) > 4 else ''} ({len(hit)} of {len(shifts)} "
                       "shifts): a stale frame or a dead sensor? (or constant by design, a "
                       "one-way clutch's off-going pressure) The model cannot tell its "
                       "effect from θ's constant terms there; check the channel")
    return out


class IdentificationProblem:
    """``model`` + ``experiments`` + weights, masks and bounds; build the cost once.

    measured: measured states (default every state that is a data channel).
    Q: "auto" (1/variance of each measured channel over the ensemble, divided by the
    number of shifts and the horizon, so J ≈ ½·mean normalized squared error), a scalar,
    a diagonal or a matrix; ``weights`` multiply the auto weights per channel.
    R0: initial-condition weight on the measured states (y0 = smoothed first sample).
    Rbar: prior weight; scalar r means R̄ = r·diag(1/s_θ²) (relative deviation).
    theta_ref: θ̄ (default: the start θ0).  free / fixed: parameter names (or boolean
    mask) estimated / held.  bounds: name -> (lo, hi) with None for no bound.
    estimate_q0: "auto" (default): "rule" for two or more shifts, "unmeasured" for one
    (measured: Combined on 10 plant shifts validates at 58 / 69 / 73 / 55 % on
    shift_010 with "rule" against −76 / −26 / 63 / 45 % with "unmeasured", median over
    10 more held-out shifts 76 / 76 / 92 / 62 % against −146 / −82 / 79 / 38 %; on a
    single shift, with
    nothing to generalize to, "unmeasured" fits the paper's Fig. 3 shift better, 97 /
    94 / 95 / 61 % against 85 / 84 / 95 / 61 %).  "unmeasured": measured states start at
    the smoothed first sample - exactly the validation rule - and the unmeasured ones are
    estimated; "all"
    / True (every state of every shift; with R0 = 0 this lets a model trade unstable
    dynamics for initial conditions: on plant data it fit training shifts and diverged
    on held-out ones), "rule" (no start value estimated, only the per-shift gains: the
    unmeasured states follow the
    first-sample rule at the current θ, as validation starts them, with its derivative
    in the Jacobian and gradient: a fit cannot buy its training fit with start values a
    new shift will not get, docs/identification_results.md; it assumes each shift
    starts quasi-steady, as a shift logged from steady driving does - for records that
    start mid-transient use "unmeasured"), or "none" / False (the start's q0 held; the
    per-shift gains are still estimated).
    nuisance: inputs that get a per-shift gain (:mod:`shiftlab.identify.nuisance`);
    "auto" (default): ``("engine_torque",)`` - the ECU torque-estimate bias - when
    there are at least 2 shifts (on one shift a gain is pure θ scale), estimated with q0
    under the prior ½·nuisance_weight/E·Σ (log g / nuisance_sigma)², which also fixes
    Σ log g = 0 (the gain's mean is confounded with θ).  None / () for none.
    nuisance_fit: "joint" (default: the gains are estimated with θ as above) or
    "pre_window": each training shift's gain is calibrated on its pre-command window at
    every θ, as validation calibrates a new shift (:func:`shiftlab.identify.nuisance.
    pre_window_program`, differentiated through, like the rule; the gain prior is kept
    on the followed gains), so a fit cannot buy its training fit with gains a new shift
    will not get; needs ``estimate_q0`` "rule" (auto's choice for two or more shifts) and
    a pre-command window (t < 0).  Measured on the Fig. 2 converter fit
    (docs/identification_results.md): the joint fit's training shifts, validated as
    held-out ones, fit at median −1658 % (its θ sits on a knife's edge only its estimated
    gains balance); "pre_window" fits them at 79 / 83 % and 10 extra held-out shifts at a
    median 68 / 68 % against 57 / 54 %, but shift_010 at 29 / 46 % against 64 / 65 %.
    input_delay_s: input name -> delay [s] of its measurement (a float means
    ``engine_torque``); the input is advanced by it (u(t) := u_meas(t + d), last value
    held), e.g. the ECU's 10 ms engine-torque delay.
    stability: keep ∂f/∂q Hurwitz at the training data's states by a Routh-Hurwitz
    penalty of weight ``stability_weight`` with decay margin ``stability_margin`` [1/s]
    (:mod:`shiftlab.identify.stability`) on the model's ``stability_blocks``.
    "linear": the blocks with linear dynamics (eq. 4's speed and torque path, where
    Hurwitz is exactly stability); "all": every block (also eq. 3's converter, whose
    linearization is only a local test); "none".  "auto" (default): the model's
    ``stability_default`` for models that declare blocks ("all" for eqs. 3&4, "linear"
    - nothing to constrain - for eq. 3 alone), "none" for user models; True = "all",
    False = "none".  Measured on plant shifts (demo seed): the unconstrained 38-θ
    one-shift fit had torque-path and converter modes at +4.9 and +11.9 1/s and
    diverged on the held-out shift, and so did the control problem built on it;
    constraining only eq. 4 still left the converter at +12.7 1/s and the control
    diverging; eq. 3 alone, driven by measured Υp and Np, validated better
    unconstrained (64 % vs 57 % engine-speed fit on shift_010; 57 % vs 29 % median over 10
    more held-out shifts).
    stability_points: points per shift (evenly spaced samples).
    torque_path: "free" (the paper's 18 entries of eq. 4's torque path, 6 of them not
    identifiable) or "canonical" (its observability canonical form: 6 entries fixed, the
    12 identifiable ones estimated; :mod:`shiftlab.identify.canonical`).  "auto"
    (default): canonical for models with the torque path unless a torque-path entry is
    fixed or bounded or ``theta_ref`` is given (those are in the paper's coordinates),
    else free.
    """

    def __init__(self, model, experiments: Sequence[Experiment], *, measured=None,
                 scales: Scales | None = None, Q="auto", weights: dict | None = None,
                 R0=0.0, Rbar=0.0, theta_ref=None, free=None, fixed=None, bounds=None,
                 estimate_q0="auto", substeps: int = 1, adjoint=None,
                 savgol_window: int = 11, nuisance="auto", nuisance_weight: float = 1e-3,
                 nuisance_sigma: float = NUISANCE_SIGMA, nuisance_fit: str = "joint",
                 input_delay_s=None,
                 stability="auto", stability_weight: float = STABILITY_WEIGHT,
                 stability_margin: float = 0.0, stability_points: int = 40,
                 torque_path: str = "auto", backend=None):
        #: where value/gradient run: None (this process) or a shiftlab.distributed backend
        self.backend = backend
        self._kw = dict(measured=measured, scales=scales, Q=Q, weights=weights, R0=R0,
                        Rbar=Rbar, theta_ref=theta_ref, free=free, fixed=fixed,
                        bounds=bounds, estimate_q0=estimate_q0, substeps=substeps,
                        adjoint=adjoint, savgol_window=savgol_window,
                        input_delay_s=input_delay_s, stability=stability,
                        stability_weight=stability_weight,
                        stability_margin=stability_margin,
                        stability_points=stability_points, torque_path=torque_path)
        model = base_model(model)
        self.base_model = model
        if isinstance(nuisance, str) and nuisance == "auto":
            nuisance = (DEFAULT_NUISANCE if len(experiments) >= 2
                        and set(DEFAULT_NUISANCE) <= set(model.input_names) else ())
        elif isinstance(nuisance, str):
            nuisance = (nuisance,)
        self.nuisance = tuple(nuisance or ())
        self.nuisance_weight = float(nuisance_weight)
        self.nuisance_sigma = float(nuisance_sigma)
        if nuisance_fit not in NUISANCE_FITS:
            raise ConfigError(f"`nuisance_fit` must be one of {', '.join(NUISANCE_FITS)}, "
                              f"got {nuisance_fit!r}")
        #: "joint" (training estimates the gains with θ) or "pre_window" (they follow θ
        #: by the validation's pre-window calibration)
        self.nuisance_fit = nuisance_fit
        if self.nuisance:
            for i in self.nuisance:
                if i not in model.input_names:
                    raise ConfigError(f"nuisance gain on unknown input `{i}`"
                                      f"{suggest(i, model.input_names)}; inputs: "
                                      f"{', '.join(model.input_names)}")
            model = InputGainModel(model, self.nuisance)
        self.model = model
        self.experiments = list(experiments)
        if not self.experiments:
            raise DataError("no experiments given; pass at least one training shift")
        self.scales = scales or Scales()
        self.substeps = int(substeps)
        self.adjoint = adjoint
        self.savgol_window = int(savgol_window)
        states = list(model.state_names)
        if measured is None:
            measured = [s for s in states if s in SIGNAL_SOURCES]
        measured = list(measured)
        model.state_index(measured)  # names check
        for m in measured:
            if m not in SIGNAL_SOURCES:
                ok = ", ".join(s for s in states if s in SIGNAL_SOURCES)
                raise ConfigError(f"state `{m}` is not a data channel and cannot be measured; "
                                  f"measurable: {ok}")
        for i in model.input_names:
            if i not in SIGNAL_SOURCES:
                raise ConfigError(f"model input `{i}` is not a data channel")
        self.measured = measured
        self.meas_idx = model.state_index(measured)
        self.unmeas_idx = [i for i in range(model.n_states) if i not in self.meas_idx]
        self.roles = Roles(
            controls=[i for i in model.input_names if i not in DISTURBANCES],
            disturbances=[i for i in model.input_names if i in DISTURBANCES],
            measured=measured, unmeasured=[states[i] for i in self.unmeas_idx])
        #: what the fit should report about this problem's data (a FitResult warning)
        self.notes: list[str] = []
        self.t = self._common_grid()
        K = self.t.size
        self.u = np.stack([e.signals(model.input_names, self.scales)[n: n + K]
                           for e, n in zip(self.experiments, self.first, strict=True)])
        if input_delay_s is not None and not isinstance(input_delay_s, dict):
            input_delay_s = {"engine_torque": float(input_delay_s)}
        self.input_delay_s = {k: float(v) for k, v in (input_delay_s or {}).items()}
        for k, d in self.input_delay_s.items():
            j = model.input_index([k])[0]
            if d:
                for e in range(len(self.experiments)):
                    self.u[e, :, j] = np.interp(self.t + d, self.t, self.u[e, :, j])
        self.y = np.stack([e.signals(measured, self.scales)[n: n + K]
                           for e, n in zip(self.experiments, self.first, strict=True)])
        for name, a in (("inputs", self.u), ("measurements", self.y)):
            if not np.all(np.isfinite(a)):
                e, k, _ = np.argwhere(~np.isfinite(a))[0]
                raise DataError(f"{self.experiments[e].name}: {name} not finite at sample "
                                f"{k}; clean or drop those samples")
        self.u.flags.writeable = False  # device copies are cached (sensitivities)
        self.notes += constant_inputs(self.u, model.input_names,
                                      [e.name for e in self.experiments])
        self.dt = float(np.median(np.diff(self.t)))
        self.y_smooth = smooth(np.swapaxes(self.y, 0, 1), self.savgol_window)
        self.y_smooth = np.swapaxes(self.y_smooth, 0, 1)
        # weights
        m = len(measured)
        var = np.mean(np.var(self.y, axis=1), axis=0)  # (m,)
        var = np.maximum(var, 1e-12 + 1e-6 * var.max())
        wts = np.ones(m)
        for k, v in (weights or {}).items():
            if k not in measured:
                raise ConfigError(f"weight for unknown channel `{k}`{suggest(k, measured)}; "
                                  f"measured: {', '.join(measured)}")
            wts[measured.index(k)] = float(v)
        T = float(self.t[-1] - self.t[0])
        if isinstance(Q, str):
            if Q != "auto":
                raise ConfigError(f"`Q` must be 'auto' or numbers, got {Q!r}")
            self.Q = np.diag(wts / var / (len(self.experiments) * T))
        else:
            Qa = np.asarray(Q, dtype=float)
            Qa = np.diag(np.broadcast_to(Qa, (m,))) if Qa.ndim < 2 else Qa
            self.Q = Qa * np.sqrt(np.outer(wts, wts))
        self.R0 = R0
        self.Rbar = Rbar
        self.theta_ref = None if theta_ref is None else np.asarray(theta_ref, float)
        # free mask and bounds
        p = model.n_params
        names = list(model.param_names)
        mask = np.ones(p, bool)
        if free is not None:
            if isinstance(free, np.ndarray) and free.dtype == bool:
                mask = free.copy()
            else:
                mask[:] = False
                mask[model.param_index(list(free))] = True
        if fixed:
            mask[model.param_index(list(fixed))] = False
        if not mask.any():
            raise ConfigError("every parameter is fixed; free at least one")
        self.free = mask
        lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
        for k, (a, b) in (bounds or {}).items():
            i = model.param_index([k])[0]
            lo[i] = -np.inf if a is None else float(a)
            hi[i] = np.inf if b is None else float(b)
            if lo[i] >= hi[i]:
                raise ConfigError(f"bounds for `{k}`: lower {a} must be below upper {b}")
        self.lower, self.upper = lo, hi
        if estimate_q0 not in (True, False, "auto", "all", "unmeasured", "rule", "none"):
            raise ConfigError("`estimate_q0` must be true, false, 'auto', 'all', "
                              f"'unmeasured', 'rule' or 'none', got {estimate_q0!r}")
        mode = {True: "all", False: "none"}.get(estimate_q0, estimate_q0)
        if mode == "auto":
            mode = "rule" if len(self.experiments) >= 2 else "unmeasured"
        self.estimate_q0 = mode
        self.gain_idx = model.gain_state_idx if self.nuisance else []
        qm = np.zeros((len(self.experiments), model.n_states), bool)
        if mode == "all":
            qm[:] = True
        elif mode == "unmeasured":
            qm[:, self.unmeas_idx] = True
        else:
            qm[:, self.gain_idx] = bool(self.nuisance)
        if nuisance_fit == "pre_window" and not self.nuisance:
            warnings.warn("nuisance_fit = \"pre_window\" has no per-shift gains to calibrate "
                          "(one training shift, or nuisance = []): it does nothing here",
                          stacklevel=2)
        if self.gains_follow:
            if mode != "rule":
                got = (f"\"{estimate_q0}\" (\"auto\" resolves to \"{mode}\" for one shift)"
                       if estimate_q0 == "auto" else f"\"{mode}\"")
                raise ConfigError(
                    f"`nuisance_fit = \"pre_window\"` needs `estimate_q0 = \"rule\"` (got {got}): "
                    "each shift then starts as validation starts it, and its gain is "
                    "calibrated from that start; set estimate_q0 = \"rule\" or nuisance_fit "
                    "= \"joint\"")
            qm[:, self.gain_idx] = False
        self.q0_mask = qm
        self.param_names = names
        mode = {True: "all", False: "none"}.get(stability, stability) if isinstance(
            stability, bool) else stability
        if mode not in ("auto", "linear", "all", "none"):
            raise ConfigError("`stability` must be 'auto', 'linear', 'all', 'none', true or "
                              f"false, got {stability!r}")
        if mode == "auto":
            declared = getattr(self.base_model, "stability_blocks", None) is not None
            mode = getattr(self.base_model, "stability_default", "linear") if declared \
                else "none"
        if not stability_weight >= 0 or not stability_margin >= 0 or stability_points < 1:
            raise ConfigError("`stability_weight` and `stability_margin` must be >= 0 and "
                              "`stability_points` >= 1")
        #: "linear", "all" or "none" (see the class docstring)
        self.stability_mode = mode if stability_weight > 0 else "none"
        self.stability_weight = float(stability_weight)
        self.stability_margin = float(stability_margin)
        self.stability_points = int(stability_points)
        self._stability = {}
        from shiftlab.identify.canonical import has_torque_path

        if torque_path not in ("auto", "free", "canonical"):
            raise ConfigError("`torque_path` must be 'auto', 'free' or 'canonical', got "
                              f"{torque_path!r}")
        if torque_path == "canonical" and not has_torque_path(self.base_model):
            raise ConfigError(f"`torque_path = \"canonical\"` needs eq. (4)'s torque path; "
                              f"{self.base_model.name} has none")
        if has_torque_path(self.base_model):
            from shiftlab.identify.canonical import torque_path_names

            tp = set(torque_path_names())
            held = [names[i] for i in np.flatnonzero(~mask) if names[i] in tp]
            held += [k for k in (bounds or {}) if k in tp]
            if theta_ref is not None:
                held.append("theta_ref")
            if held and torque_path == "canonical":
                raise ConfigError(
                    f"`torque_path = \"canonical\"` re-parametrizes eq. (4)'s torque path, "
                    f"so {', '.join(sorted(set(held)))} (fixed, bounded or a reference in "
                    "the paper's coordinates) would change meaning; use torque_path = "
                    "\"free\" or drop them")
            if torque_path == "auto":
                torque_path = "free" if held else "canonical"
        elif torque_path == "auto":
            torque_path = "free"
        #: "free" or "canonical" (see the class docstring)
        self.torque_path = torque_path

    # --- data -----------------------------------------------------------------------
    def _common_grid(self) -> np.ndarray:
        """The shifts' one time grid [s], t = 0 at each shift's command.

        Shifts must start at the same time since their command to within one sample (a
        command between samples puts segments of one log up to a sample apart): a
        shift starting more than half a sample before the latest start loses that
        leading sample (``self.first``: samples dropped per shift).  Shifts longer than
        the shortest are fitted on its length (a note in ``self.notes``, which
        :func:`fit` reports)."""
        exps = self.experiments
        taus = [e.time_from_command for e in exps]
        dt = float(np.median(np.diff(taus[0])))
        self.first = common_start([e.name for e in exps], [te[0] for te in taus], dt)
        sizes = [te.size - n for te, n in zip(taus, self.first, strict=True)]
        K = min(sizes)
        short = exps[sizes.index(K)]
        if K < 8:
            raise DataError(f"{short.name}: only {K} samples; a shift needs at least 8")
        t = taus[0][self.first[0]: self.first[0] + K]
        # a log on an absolute clock (Unix time, ~1.7e9 s) resolves steps to ~2e-7 s only
        atol = max(1e-9, 16 * np.finfo(float).eps * max(float(np.max(np.abs(e.time)))
                                                        for e in exps))
        for e, te, n in zip(exps[1:], taus[1:], self.first[1:], strict=True):
            if not np.allclose(np.diff(t), np.diff(te[n: n + K]), rtol=1e-6, atol=atol):
                raise DataError(
                    f"{e.name}: its sample times differ from {exps[0].name}'s; all shifts "
                    "must share one grid - resample them to one rate (`[data] rate_hz = 100` in "
                    "the --config TOML; Python: rate=100)")
        longer = [e.name for e, k in zip(exps, sizes, strict=True) if k > K]
        if longer:
            self.notes.append(
                f"{short.name} ends at t = {t[-1]:.4g} s ({K} samples), so "
                f"{', '.join(longer[:4])}{' ...' if len(longer) > 4 else ''} "
                f"({len(longer)} shift(s)) are used up to there only; give every shift "
                "the same window to use all their samples")
        return np.asarray(t, float)

    def residual_dof(self, free=None) -> int:
        """Degrees of freedom of the data residuals (≥ 1): measured values (shifts ×
        samples × channels) minus the free θ (``free``: a mask, default the problem's)
        minus the estimated q0 entries."""
        n_free = int(np.sum(self.free if free is None else free))
        return max(int(self.y.size) - n_free - int(self.q0_mask.sum()), 1)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.experiments]

    @property
    def n_experiments(self) -> int:
        return len(self.experiments)

    # --- initial states -------------------------------------------------------------
    def initial_states(self, theta, y_first=None, u_first=None) -> np.ndarray:
        """q0 (E, n) by the first-sample rule (module docstring) at parameters ``theta``."""
        y_first = self.y_smooth[:, 0, :] if y_first is None else np.atleast_2d(y_first)
        u_first = self.u[:, 0, :] if u_first is None else np.atleast_2d(u_first)
        base = self.base_model
        bi = [i for i in self.unmeas_idx if i not in self.gain_idx]
        q = first_sample_states(base, theta, y_first, u_first, self.meas_idx, bi)
        if not self.gain_idx:
            return q
        return np.hstack([q, np.ones((q.shape[0], len(self.gain_idx)))])

    @property
    def rule_idx(self) -> list[int]:
        """States set by the first-sample rule's quasi-steady solve (the unmeasured states
        other than per-shift gains)."""
        return [i for i in self.unmeas_idx if i not in self.gain_idx]

    def rule_states(self, theta):
        """(q_u (E, r), ∂q_u/∂θ (E, r, p)): the first-sample rule's unmeasured states at
        ``theta`` (:meth:`initial_states`, the same values and fallbacks) and their
        derivative (0 for a shift that falls back to q_u = Υp).

        Like :meth:`initial_states` (and so like validation) the rule holds per-shift
        gains at 1, and it is quasi-steady in the coordinates θ is in: in the canonical
        torque path (:mod:`shiftlab.identify.canonical`) it sets the canonical hidden
        states' rates to 0, which is not the transformed free-form start (the canonical
        form is then a different model, consistently so in training and validation)."""
        ri = self.rule_idx
        E, p = len(self.experiments), self.model.n_params
        if not ri:
            return np.zeros((E, 0)), np.zeros((E, 0, p))
        fb = _rule_start(self.base_model, self.y_smooth[:, 0, :], self.meas_idx, ri)
        qu, dq, ok = (np.asarray(a) for a in _rule_program(self.base_model, ri, True)(
            jit_arg(theta), jit_arg(fb), jit_arg(self.u[:, 0, :])))
        return (np.where(ok[:, None], qu, fb[:, ri]),
                np.where(ok[:, None, None], dq, 0.0))

    @property
    def gains_follow(self) -> bool:
        """True when training sets the per-shift gains by the pre-window calibration at
        every θ (``nuisance_fit = "pre_window"``, with nuisance gains)."""
        return bool(self.nuisance) and self.nuisance_fit == "pre_window"

    @property
    def follow_idx(self) -> list[int]:
        """q0 entries that training sets from θ: the rule's unmeasured states
        (estimate_q0="rule") and, with :attr:`gains_follow`, the gains."""
        idx = self.rule_idx if self.estimate_q0 == "rule" else []
        return idx + (self.gain_idx if self.gains_follow else [])

    def followed_states(self, theta, q0, derivatives: bool = True):
        """(values (E, r), ∂/∂θ (E, r, p)) of the :attr:`follow_idx` entries at θ: the
        first-sample rule's (:meth:`rule_states`) and then the gains calibrated on each
        shift's pre-command window from that start (:meth:`pre_window_gains`), their
        derivative chained through the rule.  ``q0``: the other entries (held).
        ``derivatives=False``: the gains' derivative is left out (zeros; it is most of
        the calibration's cost)."""
        E, p = len(self.experiments), self.model.n_params
        q = np.array(q0, float)
        vals, ders = [], []
        ri = [i for i in self.follow_idx if i not in self.gain_idx]
        dqu = np.zeros((E, 0, p))
        if ri:
            qu, dqu = self.rule_states(theta)
            q[:, ri] = qu
            vals.append(qu), ders.append(dqu)
        if self.gains_follow:
            g, dth, dq = self.pre_window_gains(theta, q, derivatives=derivatives)[:3]
            if ri:
                dth = dth + np.einsum("egr,erp->egp", dq[..., ri], dqu)
            vals.append(g), ders.append(dth)
        if not vals:
            return np.zeros((E, 0)), np.zeros((E, 0, p))
        return np.concatenate(vals, axis=1), np.concatenate(ders, axis=1)

    def check_pre_window(self) -> None:
        """Refuse training shifts without a pre-command window under
        ``nuisance_fit = "pre_window"`` (a held-out shift without one gets g = 1)."""
        k_pre = int(np.sum(self.t < 0.0))
        if self.gains_follow and k_pre < 3:
            raise ConfigError(
                f"`nuisance_fit = \"pre_window\"` calibrates each training shift's gain on its "
                f"samples before the shift command (t < 0); these shifts have {k_pre} "
                f"(they start {self.t[0]:g} s from the command): give them a window of at "
                "least 3 samples before the shift command (time since the command: `time_s` "
                "minus the sidecar's command_time_s), or use nuisance_fit = \"joint\"")

    def pre_window_gains(self, theta, q0, data: IdentificationProblem | None = None, *,
                         derivatives: bool = True, failed: str = "nan"):
        """(g, ∂g/∂θ, ∂g/∂q0, info) of the shifts of ``data`` (default: this problem's
        training shifts) calibrated on their pre-command windows from start ``q0`` at θ
        (:func:`shiftlab.identify.nuisance.pre_window_gains`) with this problem's channel
        weights and gain prior: the one calibration training follows and validation
        uses.  ``failed``: "nan" (training: the point is invalid) or "one" (validation)."""
        from shiftlab.identify.nuisance import pre_window_gains

        d = self if data is None else data
        q, n_train = self.calibration
        return pre_window_gains(
            d.model, theta, q0, d.t, d.u, d.y, q,
            weight=self.nuisance_weight, sigma=self.nuisance_sigma,
            n_train=n_train, substeps=d.substeps, meas_idx=d.meas_idx,
            failed=failed, derivatives=derivatives)

    #: (channel weights (m,), training shifts) the pre-window calibration uses, where they
    #: are not this problem's own: a fit's, for its held-out shifts validated later
    #: (:mod:`shiftlab.identify.heldout`); None: ``diag(Q)`` and ``n_experiments``
    calibration_from: tuple | None = None

    def setup(self) -> dict:
        """What simulating and scoring a shift under this problem takes, in result.json's
        ``setup``: a fit's held-out shifts validated later are scored under it
        (:mod:`shiftlab.identify.heldout`; the model and scales are recorded apart)."""
        q, n = self.calibration
        return {"measured": list(self.measured), "substeps": self.substeps,
                "savgol_window": self.savgol_window,
                "input_delay_s": dict(self.input_delay_s),
                "estimate_q0": self.estimate_q0, "nuisance": list(self.nuisance),
                "nuisance_weight": self.nuisance_weight,
                "nuisance_sigma": self.nuisance_sigma, "nuisance_fit": self.nuisance_fit,
                "calibration_weights": [float(x) for x in q], "n_train": n}

    @property
    def calibration(self) -> tuple[np.ndarray, int]:
        """(channel weights, training-shift count) of :meth:`pre_window_gains`."""
        if self.calibration_from is not None:
            q, n = self.calibration_from
            return np.asarray(q, float), int(n)
        return np.diag(self.Q), self.n_experiments

    def chain_q0(self, jt, jq, dq):
        """∂ŷ/∂θ with the :attr:`follow_idx` q0 entries set from θ: jt + ∂ŷ/∂q_f ·
        ∂q_f/∂θ, from :func:`sensitivities`' jt (E,K,m,p), jq (E,K,m,n) and
        :meth:`followed_states`' derivative dq (E, r, p)."""
        return jt + np.einsum("ekmr,erp->ekmp", jq[..., self.follow_idx], dq)

    def without_nuisance(self) -> IdentificationProblem:
        """The same problem (data, weights, delays) on the base model, no gains."""
        return IdentificationProblem(self.base_model, self.experiments, nuisance=(),
                                     **self._kw)

    def with_free(self, free, torque_path: str | None = None) -> IdentificationProblem:
        """The same problem (data, weights, its stability penalty and compiled programs
        shared) with the free mask ``free``; ``torque_path``: the coordinates θ is already
        in ("free" keeps a fit from converting it again)."""
        import copy

        p = copy.copy(self)
        p.free = np.array(free, bool)
        if torque_path is not None:
            p.torque_path = torque_path
        return p

    @functools.cached_property
    def device_inputs(self):
        """(u, h) on the device, transferred once per problem (``u`` is read-only)."""
        return to_device(self.u), to_device(np.diff(self.t))

    def with_experiments(self, experiments) -> IdentificationProblem:
        """Same settings (model, nuisance, delays, weights rule) on other shifts."""
        kw = {**self._kw, "estimate_q0": self.estimate_q0}  # resolved, not "auto"
        return IdentificationProblem(self.model, experiments, nuisance=self.nuisance,
                                     nuisance_weight=self.nuisance_weight,
                                     nuisance_sigma=self.nuisance_sigma,
                                     nuisance_fit=self.nuisance_fit, **kw)

    # --- stability ----------------------------------------------------------------------
    @property
    def stability(self) -> bool:
        """True when the fit is stability-constrained (``stability_mode`` not "none")."""
        return self.stability_mode != "none"

    def stability_penalty(self, mode: str | None = None) -> StabilityPenalty | None:
        """The Routh-Hurwitz penalty at this problem's data points (None when off).

        mode: "linear" / "all" blocks (default: the problem's ``stability_mode``).
        Points: ``stability_points`` evenly spaced samples of every shift; measured
        states = the smoothed measurements, unmeasured ones = their fallback start value
        (the matching measured state for ``<name>_1/_2``, else 0; eq. 4's Jacobian does
        not depend on them), inputs = the measured inputs (gain 1).
        """
        mode = self.stability_mode if mode is None else mode
        if mode == "none":
            return None
        key = (mode, self.stability_weight, self.stability_margin, self.stability_points)
        if key in self._stability:
            return self._stability[key]
        base = self.base_model
        E, K = self.y.shape[:2]
        ks = np.unique(np.linspace(0, K - 1, min(self.stability_points, K)).round().astype(int))
        ys = self.y_smooth[:, ks, :]
        q = _rule_start(base, ys.reshape(-1, ys.shape[-1]), self.meas_idx, self.rule_idx)
        u = self.u[:, ks, :].reshape(-1, self.u.shape[-1])
        blocks = linear_blocks(base, q, u) if mode == "linear" else None
        if blocks == []:
            pen = None
        else:
            pen = StabilityPenalty(base, q, u, blocks=blocks, weight=self.stability_weight,
                                   margin=self.stability_margin)
        self._stability[key] = pen
        return pen

    # --- costs ------------------------------------------------------------------------
    def cost(self, theta_ref=None, Rbar=None) -> OutputErrorCost:
        """The output-error cost J (θ, q0) of this problem (jit shared between calls)."""
        p = self.model.n_params
        th_ref = self.theta_ref if theta_ref is None else theta_ref
        th_ref = np.zeros(p) if th_ref is None else th_ref
        R0 = self.R0 * np.diag(np.diag(self.Q)) * (self.t[-1] - self.t[0]) if np.ndim(
            self.R0) == 0 else self.R0
        if self.backend is not None:  # same cost, shards of shifts on a cluster
            return self.backend.build_arrays(
                self.model, self.t, self.u, self.y, self.measured, names=self.names, Q=self.Q,
                R0=R0, y0=self.y_smooth[:, 0, :], adjoint=self.adjoint,
                substeps=self.substeps, Rbar=self.Rbar if Rbar is None else Rbar,
                theta_ref=th_ref)
        return OutputErrorCost(self.model, self.t, self.u, self.y, self.measured,
                               Q=self.Q, R0=R0, Rbar=self.Rbar if Rbar is None else Rbar,
                               theta_ref=th_ref, y0=self.y_smooth[:, 0, :],
                               adjoint=self.adjoint, substeps=self.substeps)

    def nuisance_prior(self, q0) -> float:
        """½·w/E·Σ (log g / σ)² of the shifts' gains in ``q0`` (0 without nuisance)."""
        if not self.gain_idx or not self.q0_mask[:, self.gain_idx].any():
            return 0.0
        g = np.asarray(q0, float)[:, self.gain_idx]
        if np.any(g <= 0):
            return np.inf
        return gain_prior(np.log(g), self.nuisance_weight, self.nuisance_sigma,
                          self.n_experiments)[0]

    def objective(self, theta, q0, **cost_kw) -> float:
        """What :func:`fit` minimizes and reports as ``cost``: J + gain prior + stability."""
        pen = self.stability_penalty()
        return (float(self.cost(**cost_kw).value(theta, q0)) + self.nuisance_prior(q0)
                + (pen.value(theta) if pen is not None else 0.0))

    def predict(self, theta, q0) -> np.ndarray:
        """Model states (E, K, n) (NaN after leaving the valid region)."""
        from shiftlab.integrate import simulate

        return simulate(self.model, theta, q0, self.t, self.u, self.substeps).states


def _rule_step(model, ri, theta, q, u0):
    """The first-sample rule's Newton step from q for the states ``ri``: (q_u, ok); ok
    False (use the fallback) for a near-singular system, a non-finite or a |q_u| > 50
    result.  Exact in one step for eq. (4), which is linear in Υp1, Υp2."""
    ri = np.asarray(ri)
    A = jax.jacfwd(model.rhs)(q, theta, u0)[ri][:, ri]
    qu = q[ri] - jnp.linalg.solve(A, model.rhs(q, theta, u0)[ri])
    ok = (jnp.linalg.cond(A) < 1e8) & jnp.all(jnp.isfinite(qu)) & (jnp.max(jnp.abs(qu)) <= 50)
    return qu, ok


_RULE_CACHE: dict = {}


def _rule_program(model, ri, derivative: bool):
    """The jitted rule (cached per model, states and kind): one shift (θ, q (n,), u0)
    -> (q_u, ok) - shape-free, shared by every problem of the model - or, with
    ``derivative``, all shifts at once (θ, q (E,n), u (E,n_in)) -> (q_u (E,r), ∂q_u/∂θ
    (E,r,p), ok (E,)) for the fits that differentiate through it."""
    key = (model, tuple(ri), derivative)
    if key not in _RULE_CACHE:
        step = partial(_rule_step, model, tuple(ri))
        if not derivative:
            _RULE_CACHE[key] = jit_fast(step)
        else:
            def one(theta, q, u0):
                qu, ok = step(theta, q, u0)
                return qu, jax.jacfwd(lambda th: step(th, q, u0)[0])(theta), ok

            _RULE_CACHE[key] = jit_fast(jax.vmap(one, in_axes=(None, 0, 0)))
    return _RULE_CACHE[key]


def _rule_start(model, y_first, meas_idx, unmeas_idx) -> np.ndarray:
    """The rule's starting point (E, n): measured states from ``y_first``; the unmeasured
    ones at the fallback, Υp for Υp1, Υp2 (a state named like a measured one plus a
    suffix), else 0."""
    q0 = np.zeros((y_first.shape[0], model.n_states))
    q0[:, meas_idx] = y_first
    mi = {s: i for i, s in enumerate(model.state_names)}
    for i in unmeas_idx:
        stem = model.state_names[i].rsplit("_", 1)[0]
        if stem in mi and mi[stem] in meas_idx:
            q0[:, i] = q0[:, mi[stem]]
    return q0


def first_sample_states(model, theta, y_first, u_first, meas_idx, unmeas_idx):
    """q0 (E, n): measured states from ``y_first``, unmeasured ones quasi-steady
    (:func:`_rule_step`, else the fallback of :func:`_rule_start`)."""
    q0 = _rule_start(model, y_first, meas_idx, unmeas_idx)
    if not unmeas_idx:
        return q0
    step = _rule_program(model, unmeas_idx, derivative=False)
    th = jit_arg(theta)
    for e in range(q0.shape[0]):
        qu, ok = step(th, jit_arg(q0[e]), jit_arg(u_first[e]))
        if bool(ok):
            q0[e, unmeas_idx] = np.asarray(qu)
    return q0


# --- predictions and their Jacobian (Gauss-Newton, covariance) -----------------------


def _sensitivity_program(model, substeps, meas_idx):
    """The jitted (θ, q0 (E,n), u, h) -> (states, valid, ∂ŷ/∂θ, ∂ŷ/∂q0) program.

    Forward sensitivities S = ∂q/∂(θ, q0) (n × (p+n) per shift) are carried through the
    scan next to q: each step pushes the p+n tangents through the RK4 step by one
    vmapped JVP.  The same derivatives as ``jax.jacfwd`` of the whole scan (tested to
    1e-12 of the largest entry; measured 3e-16), traced from one step instead of scan-JVP
    fixed points and scan batching: 0.1 s instead of 0.3-0.9 s to trace.
    """
    step = make_step(model.rhs, substeps)
    meas = list(meas_idx)

    def sensitivity_scan(theta, q0, u, h):
        E, n = q0.shape
        p = theta.size
        t_theta = jnp.concatenate([jnp.eye(p), jnp.zeros((n, p))])  # θ tangents (p+n, p)
        S0 = jnp.broadcast_to(jnp.concatenate([jnp.zeros((n, p)), jnp.eye(n)], axis=1),
                              (E, n, p + n))

        def one(q, S, u0, u1, hk):  # one shift, one step: q_{k+1}, S_{k+1}
            f = lambda qq, th: step(qq, th, u0, u1, hk)  # noqa: E731
            qn, dq = jax.vmap(lambda a, b: jax.jvp(f, (q, theta), (a, b)),
                              out_axes=(None, 0))(S.T, t_theta)
            return qn, dq.T

        batched = jax.vmap(one, in_axes=(0, 0, 0, 0, None))
        ut = jnp.swapaxes(u, 0, 1)  # (K, E, n_in)

        def body(carry, xs):
            qn, Sn = batched(*carry, *xs)
            return (qn, Sn), (qn, Sn[:, meas])

        _, (qs, Ss) = jax.lax.scan(body, (q0, S0), (ut[:-1], ut[1:], h))
        qs = jnp.concatenate([q0[:, None], jnp.swapaxes(qs, 0, 1)], axis=1)  # (E,K,n)
        Ss = jnp.concatenate([S0[:, None, meas], jnp.swapaxes(Ss, 0, 1)], axis=1)
        ok = jnp.cumprod(model.valid(qs).astype(jnp.int32), axis=1).astype(bool)
        qs = jnp.where(ok[..., None], qs, jnp.nan)  # as simulate(): NaN once invalid
        return qs, ok[:, -1], Ss[..., :p], Ss[..., p:]

    return jit_fast(sensitivity_scan)


_SENS_CACHE: dict = {}


def _sensitivity_programs(problem: IdentificationProblem):
    key = (problem.model, problem.substeps, tuple(problem.meas_idx))
    if key not in _SENS_CACHE:
        _SENS_CACHE[key] = _sensitivity_program(*key)
    return _SENS_CACHE[key]


def precompile_fit(problem: IdentificationProblem, geodesic: bool = True) -> list:
    """Start compiling the programs a Gauss-Newton fit of ``problem`` runs on compile
    threads (:meth:`shiftlab.device.Program.precompile`) while the fit computes its
    start; each program's first call waits for its compile.  First those the start's
    check and every step need (the forward sensitivities, the stability penalty's
    Jacobian), then, after them, what the probe of ``geodesic`` steps needs (the
    simulation, the penalty's rows; compiled side by side with the first, they slowed
    them).  -> the compiles' futures.  Cold fits: benchmarks/bench_identify.py."""
    from shiftlab.integrate import precompile_simulation

    E, n, p = problem.n_experiments, problem.model.n_states, problem.model.n_params
    theta, q0 = np.zeros(p), np.zeros((E, n))
    first = [_sensitivity_programs(problem).precompile(theta, q0, *problem.device_inputs)]
    pen = problem.stability_penalty()  # (its blocks may need a small compile of their own)
    if pen is not None:
        first.append(pen.precompile())
    later = []
    if geodesic:
        later.append(precompile_simulation(problem.model, q0, problem.t, problem.u,
                                           problem.substeps, after=first))
        if pen is not None:
            later.append(pen.precompile(rows=True, after=first))
    return first + later


def sensitivities(problem: IdentificationProblem, theta, q0):
    """(states (E,K,n), valid (E,), ∂ŷ/∂θ (E,K,m,p), ∂ŷ/∂q0 (E,K,m,n)) by forward
    sensitivities: the simulation and its exact derivatives in one compiled program.

    States are NaN from a shift's first invalid sample on (as :meth:`predict`);
    ``valid[e]`` says whether shift e stayed valid.  The q0 Jacobian is per shift (each
    shift's outputs depend only on its own q0).
    """
    program = _sensitivity_programs(problem)
    qs, ok, jt, jq = program(jit_arg(theta), jit_arg(q0), *problem.device_inputs)
    return np.asarray(qs), np.asarray(ok), np.asarray(jt), np.asarray(jq)


def output_jacobian(problem: IdentificationProblem, theta, q0, q0_free: bool = True):
    """(ŷ (E,K,m), ∂ŷ/∂θ (E,K,m,p), ∂ŷ/∂q0 (E,K,m,n)); see :func:`sensitivities`.

    ŷ is NaN from a shift's first invalid sample on (as :meth:`predict`); the
    derivatives are not masked.  ``q0_free`` is accepted for compatibility and ignored
    (the q0 Jacobian is always returned, as before).
    """
    qs, _, jt, jq = sensitivities(problem, theta, q0)
    return qs[..., list(problem.meas_idx)], jt, jq

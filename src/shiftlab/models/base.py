"""The model protocol: named states, inputs and parameters, and a pure ``rhs``.

A model is anything with ``state_names``, ``input_names``, ``param_names`` and a pure
JAX function ``rhs(q, theta, u) -> dq/dt`` for one experiment (q: (n,), theta: (p,),
u: (n_inputs,)).  Derivatives come from JAX; no model writes a Jacobian by hand.
:class:`FunctionModel` wraps a user's plain function.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from shiftlab._jax import jnp
from shiftlab.errors import ModelError, suggest

#: turbine speeds at or below this (normalized) make a simulation invalid (N_f/N_t)
TURBINE_SPEED_EPS = 1e-3


class Model:
    """Base class: subclasses set the name tuples and implement :meth:`rhs`."""

    name: str = "model"
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    param_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    #: groups of states whose Jacobian blocks carry the spectrum (block-triangular ∂f/∂q);
    #: None: one block of all states (see :mod:`shiftlab.identify.stability`)
    stability_blocks: tuple[tuple[str, ...], ...] | None = None
    #: which blocks an identification constrains by default: "linear" or "all"
    stability_default: str = "linear"

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_params(self) -> int:
        return len(self.param_names)

    def rhs(self, q, theta, u):  # pragma: no cover - abstract
        raise NotImplementedError

    # models are static arguments of jitted functions: equal models share compilations
    def _static_key(self):
        return ()

    def __eq__(self, other):
        return type(self) is type(other) and self._static_key() == other._static_key()

    def __hash__(self):
        return hash((type(self), self._static_key()))

    def valid(self, q):
        """True where the state ``q`` (..., n) is inside the model's valid region."""
        ok = jnp.all(jnp.isfinite(q), axis=-1)
        if "turbine_speed" in self.state_names:
            ok = ok & (q[..., self.state_names.index("turbine_speed")] > TURBINE_SPEED_EPS)
        return ok

    # name lookups with helpful errors ---------------------------------------------
    def _index(self, names: Sequence[str], kind: str, pool: tuple[str, ...]) -> list[int]:
        out = []
        for n in names:
            if n not in pool:
                raise ModelError(
                    f"{self.name} has no {kind} `{n}`{suggest(n, pool)}; "
                    f"its {kind}s are: {', '.join(pool)}"
                )
            out.append(pool.index(n))
        return out

    def state_index(self, names: Sequence[str]) -> list[int]:
        return self._index(names, "state", self.state_names)

    def input_index(self, names: Sequence[str]) -> list[int]:
        return self._index(names, "input", self.input_names)

    def param_index(self, names: Sequence[str]) -> list[int]:
        return self._index(names, "parameter", self.param_names)

    def theta_from_dict(self, values: dict[str, float], base=None) -> np.ndarray:
        """Parameter vector from a name -> value dict (missing names taken from ``base``)."""
        theta = np.array(self.nominal_theta() if base is None else base, dtype=float)
        for i, k in zip(self.param_index(list(values)), values, strict=True):
            theta[i] = float(values[k])
        return theta

    def theta_to_dict(self, theta) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.param_names, np.asarray(theta), strict=True)}

    def nominal_theta(self) -> np.ndarray:
        """A stable, shift-like parameter vector (normalized units, time in seconds)."""
        raise ModelError(f"{self.name} defines no nominal parameter vector; pass `theta`")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(states={list(self.state_names)}, "
            f"inputs={list(self.input_names)}, params={self.n_params})"
        )


@dataclass(frozen=True, eq=False)
class FunctionModel(Model):
    """Any user model: a pure JAX ``rhs(q, theta, u)`` plus its names.

    Example::

        m = FunctionModel(lambda q, th, u: -th[0] * q + u, ["x"], ["u"], ["k"])
    """

    fn: Callable = field(repr=False, default=None)
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    param_names: tuple[str, ...] = ()
    name: str = "user model"
    theta0: tuple[float, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "input_names", tuple(self.input_names))
        object.__setattr__(self, "param_names", tuple(self.param_names))
        if self.fn is None or not callable(self.fn):
            raise ModelError("FunctionModel needs a callable `fn(q, theta, u)`")
        if not self.state_names:
            raise ModelError("FunctionModel needs at least one name in `state_names`")

    def rhs(self, q, theta, u):
        return self.fn(q, theta, u)

    def _static_key(self):
        return (self.fn, self.state_names, self.input_names, self.param_names)

    __eq__ = Model.__eq__
    __hash__ = Model.__hash__

    def nominal_theta(self) -> np.ndarray:
        if self.theta0 is None:
            return super().nominal_theta()
        return np.asarray(self.theta0, dtype=float)

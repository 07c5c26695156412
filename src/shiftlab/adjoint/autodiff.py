"""Reference gradient: ``jax.grad`` straight through the ``lax.scan`` RK4 simulation.

Exact like the discrete adjoint but slower (the scan's transpose re-walks every step).
Used as a peer in benchmarks and as the reverse-mode reference in gradient checks.
"""

from __future__ import annotations

from shiftlab._jax import jax
from shiftlab.adjoint.discrete import value as _value
from shiftlab.adjoint.terms import CostData, CostSpec


def value_and_grad(spec: CostSpec, theta, q0, d: CostData, wrt=("theta", "u")):
    def J(th, q0_, u):
        return _value(spec, th, q0_, d._replace(u=u))

    val, (g_th, g_q0, g_u) = jax.value_and_grad(J, argnums=(0, 1, 2))(theta, q0, d.u)
    return val, g_th, g_q0, g_u

"""The discrete adjoint as one compiled loop: the model's rhs and its VJP, traced by JAX
and emitted as scalar Numba code (no model is written twice by hand).

Why.  On small ensembles the XLA path is bound by per-step loop overhead, not
arithmetic: the standard problem's forward cost takes as long as a hand-written Numba
adjoint (docs/benchmarks.md).  Here ``jax.make_jaxpr`` of ``rhs(q, θ, u)`` and of its
VJP is translated primitive by primitive into straight-line scalar Python (vectors of
the model's small, static sizes become one name per entry), compiled with ``numba.njit``
together with the RK4 forward, the stage-by-stage transposed RK4 backward sweep of
:mod:`shiftlab.adjoint.discrete` and the data term.  Same arithmetic as the JAX path (the
gradients agree to rounding); a model whose jaxpr uses a primitive not listed in
``_BINARY``/``_UNARY``/handled below is refused with the primitive's name.

Scope: output maps that select states (:class:`OutputErrorCost`), ``substeps = 1``,
gradients with respect to θ and q0 (not the inputs).
"""

from __future__ import annotations

import itertools

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.errors import ModelError

try:  # the public home of Literal moved between JAX versions
    from jax.extend.core import Literal
except ImportError:  # pragma: no cover
    from jax.core import Literal

_BINARY = {"add": "+", "add_any": "+", "sub": "-", "mul": "*", "div": "/"}
_COMPARE = {"gt": ">", "lt": "<", "ge": ">=", "le": "<=", "eq": "==", "ne": "!="}
_UNARY = {"neg": "-({})", "exp": "math.exp({})", "log": "math.log({})",
          "sqrt": "math.sqrt({})", "tanh": "math.tanh({})", "sin": "math.sin({})",
          "cos": "math.cos({})", "abs": "abs({})", "log1p": "math.log1p({})"}


class _Emitter:
    """Scalarized straight-line code of a jaxpr: every value is a name or a list of
    names (one per entry of a 1-D value; 0-D values are plain names)."""

    def __init__(self):
        self.lines: list[str] = []
        self._ids = itertools.count()

    def fresh(self) -> str:
        return f"v{next(self._ids)}"

    def assign(self, expr: str) -> str:
        name = self.fresh()
        self.lines.append(f"    {name} = {expr}")
        return name

    def run(self, jaxpr, consts, args):
        env = {}

        def read(v):
            if isinstance(v, Literal):
                val = np.asarray(v.val)
                if val.ndim == 0:
                    return repr(float(val)) if val.dtype.kind == "f" else repr(val.item())
                return [repr(float(x)) for x in val.ravel()]
            return env[v]

        for v, c in zip(jaxpr.constvars, consts, strict=True):
            c = np.asarray(c)
            env[v] = repr(float(c)) if c.ndim == 0 else [repr(float(x)) for x in c.ravel()]
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eq in jaxpr.eqns:
            ins = [read(v) for v in eq.invars]
            outs = self.eqn(eq, ins)
            for v, o in zip(eq.outvars, outs, strict=True):
                env[v] = o
        return [read(v) for v in jaxpr.outvars]

    def _elementwise(self, fmt, ins):
        vec = [x for x in ins if isinstance(x, list)]
        if not vec:
            return self.assign(fmt(*ins))
        n = len(vec[0])
        return [self.assign(fmt(*[x[i] if isinstance(x, list) else x for x in ins]))
                for i in range(n)]

    def eqn(self, eq, ins):
        name = eq.primitive.name
        if name in _BINARY:
            op = _BINARY[name]
            return [self._elementwise(lambda a, b: f"{a} {op} {b}", ins)]
        if name in _COMPARE:
            op = _COMPARE[name]
            return [self._elementwise(lambda a, b: f"{a} {op} {b}", ins)]
        if name in _UNARY:
            fmt = _UNARY[name]
            return [self._elementwise(lambda a: fmt.format(a), ins)]
        if name == "max":
            return [self._elementwise(lambda a, b: f"max({a}, {b})", ins)]
        if name == "min":
            return [self._elementwise(lambda a, b: f"min({a}, {b})", ins)]
        if name == "integer_pow":  # products, not pow(): x**-2 -> 1.0 / (x * x)
            y = int(eq.params["y"])

            def power(a, y=y):
                if y == 0:
                    return "1.0"
                prod = " * ".join([a] * abs(y))
                return f"({prod})" if y > 0 else f"1.0 / ({prod})"

            return [self._elementwise(power, ins)]
        if name == "select_n":
            pred, *cases = ins
            if len(cases) != 2:
                raise ModelError("numba kernel: select_n with more than two cases")
            return [self._elementwise(lambda p, a, b: f"({b} if {p} else {a})",
                                      [pred, *cases])]
        if name in ("convert_element_type", "copy", "copy_p", "stop_gradient"):
            x = ins[0]
            if eq.params.get("new_dtype") is not None and np.dtype(
                    eq.params["new_dtype"]).kind == "f":
                return [self._elementwise(lambda a: f"float({a})", [x])]
            return [x]
        if name == "unstack":
            return list(ins[0])
        if name == "stack":
            return [list(ins)]
        if name in ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call"):
            inner = eq.params.get("jaxpr") or eq.params.get("call_jaxpr")
            return self.run(inner.jaxpr, inner.consts, ins)
        if name == "broadcast_in_dim" and not eq.params["shape"]:
            return [ins[0]]
        if name == "broadcast_in_dim" and len(eq.params["shape"]) == 1 and not isinstance(
                ins[0], list):
            return [[ins[0]] * int(eq.params["shape"][0])]
        if name == "concatenate":
            return [[x for part in ins for x in (part if isinstance(part, list) else [part])]]
        if name == "slice" and isinstance(ins[0], list) and len(eq.params["start_indices"]) == 1:
            a, b = eq.params["start_indices"][0], eq.params["limit_indices"][0]
            st = (eq.params.get("strides") or (1,))[0]
            return [ins[0][a:b:st]]
        if name == "pad" and len(eq.params["padding_config"]) == 1:
            x, pv = ins
            x = x if isinstance(x, list) else [x]
            lo, hi, interior = eq.params["padding_config"][0]
            body = []
            for j, v in enumerate(x):
                body += [v] + ([pv] * interior if j < len(x) - 1 else [])
            body = [pv] * max(lo, 0) + body[max(-lo, 0):] + [pv] * max(hi, 0)
            return [body[:len(body) + hi] if hi < 0 else body]
        if name == "split" and isinstance(ins[0], list) and eq.params.get("axis", 0) == 0:
            out, a = [], 0
            for size in eq.params["sizes"]:
                out.append(ins[0][a:a + int(size)])
                a += int(size)
            return out
        if name == "squeeze":
            x = ins[0]
            return [x[0] if isinstance(x, list) and len(x) == 1 else x]
        if name == "reduce_sum":
            x = ins[0]
            return [self.assign(" + ".join(x)) if isinstance(x, list) else x]
        raise ModelError(f"numba kernel: the model's jaxpr uses `{name}`, which the "
                         "generated kernel does not handle; use DiscreteAdjoint()")


def _function_source(name, fn, shapes, outs_spec):
    """Source of ``def name(<arrays>, <out arrays>)`` computing ``fn`` on 1-D arrays.

    shapes: sizes of the 1-D array arguments; outs_spec: (array name, mode) per output,
    mode "=" (write) or "+=" (accumulate)."""
    em = _Emitter()
    args = [f"a{i}" for i in range(len(shapes))]
    closed = jax.make_jaxpr(fn)(*[jnp.zeros(n, jnp.float64) for n in shapes])
    inputs = [[f"{a}[{j}]" for j in range(n)] for a, n in zip(args, shapes, strict=True)]
    outs = em.run(closed.jaxpr, closed.consts, inputs)
    body = list(em.lines)
    if outs_spec is None:  # return the (single, 1-D) output as a tuple: registers
        vals = outs[0] if isinstance(outs[0], list) else [outs[0]]
        return "\n".join([f"def {name}({', '.join(args)}):", *body,
                          f"    return ({', '.join(vals)},)"])
    for (arr, mode), val in zip(outs_spec, outs, strict=True):
        vals = val if isinstance(val, list) else [val]
        for j, v in enumerate(vals):
            body.append(f"    {arr}[{j}] {mode} {v}")
    head = f"def {name}({', '.join(args + [o for o, _ in outs_spec])}):"
    return "\n".join([head, *body, "    return 0"])


_DRIVER = '''
def forward_backward(theta, q0, u, y, h, w, meas, Qm, valid_idx, eps):
    E, K, ni = u.shape
    n = q0.shape[1]
    m = meas.size
    nt = theta.size
    G = np.zeros((E, nt))  # per experiment (prange: no shared accumulator)
    g_q0 = np.zeros((E, n))
    Je = np.zeros(E)
    bad = np.zeros(E, np.bool_)
    for e in prange(E):
        ub = np.empty(ni)
        qs = np.empty((K, n))
        XS = np.empty((K - 1, 4, n))
        lam = np.empty(n)
        kap = np.empty(n)
        s = np.empty((4, n))
        r = np.empty(m)
        g_th = G[e]
        for i in range(n):
            qs[0, i] = q0[e, i]
        for k in range(K - 1):
            hk = h[k]
            for j in range(ni):
                ub[j] = 0.5 * (u[e, k, j] + u[e, k + 1, j])
            for i in range(n):
                XS[k, 0, i] = qs[k, i]
            k1 = rhs(XS[k, 0], theta, u[e, k])
            for i in range(n):
                XS[k, 1, i] = qs[k, i] + 0.5 * hk * k1[i]
            k2 = rhs(XS[k, 1], theta, ub)
            for i in range(n):
                XS[k, 2, i] = qs[k, i] + 0.5 * hk * k2[i]
            k3 = rhs(XS[k, 2], theta, ub)
            for i in range(n):
                XS[k, 3, i] = qs[k, i] + hk * k3[i]
            k4 = rhs(XS[k, 3], theta, u[e, k + 1])
            for i in range(n):
                qs[k + 1, i] = qs[k, i] + (hk / 6.0) * (k1[i] + 2.0 * k2[i]
                                                        + 2.0 * k3[i] + k4[i])
        ok = True
        for k in range(K):
            for i in range(n):
                if not np.isfinite(qs[k, i]):
                    ok = False
            if valid_idx >= 0 and not qs[k, valid_idx] > eps:
                ok = False
        if not ok:
            bad[e] = True
            continue
        J = 0.0
        for k in range(K):
            for c in range(m):
                r[c] = qs[k, meas[c]] - y[e, k, c]
            for c in range(m):
                acc = 0.0
                for d in range(m):
                    acc += Qm[c, d] * r[d]
                J += 0.5 * w[k] * r[c] * acc
        Je[e] = J
        for i in range(n):
            lam[i] = 0.0
        for c in range(m):
            acc = 0.0
            for d in range(m):
                acc += Qm[c, d] * (qs[K - 1, meas[d]] - y[e, K - 1, d])
            lam[meas[c]] += w[K - 1] * acc
        # backward sweep: the exact transpose of each RK4 step
        for k in range(K - 2, -1, -1):
            hk = h[k]
            for j in range(ni):
                ub[j] = 0.5 * (u[e, k, j] + u[e, k + 1, j])
            for i in range(n):
                kap[i] = (hk / 6.0) * lam[i]
            vjp(XS[k, 3], theta, u[e, k + 1], kap, s[3], g_th)
            for i in range(n):
                kap[i] = (hk / 3.0) * lam[i] + hk * s[3, i]
            vjp(XS[k, 2], theta, ub, kap, s[2], g_th)
            for i in range(n):
                kap[i] = (hk / 3.0) * lam[i] + 0.5 * hk * s[2, i]
            vjp(XS[k, 1], theta, ub, kap, s[1], g_th)
            for i in range(n):
                kap[i] = (hk / 6.0) * lam[i] + 0.5 * hk * s[1, i]
            vjp(XS[k, 0], theta, u[e, k], kap, s[0], g_th)
            for i in range(n):
                lam[i] += s[0, i] + s[1, i] + s[2, i] + s[3, i]
            for c in range(m):
                acc = 0.0
                for d in range(m):
                    acc += Qm[c, d] * (qs[k, meas[d]] - y[e, k, d])
                lam[meas[c]] += w[k] * acc
        for i in range(n):
            g_q0[e, i] = lam[i]
    if bad.any():
        return np.inf, G[0], g_q0
    g = np.zeros(nt)
    J = 0.0
    for e in range(E):
        J += Je[e]
        for i in range(nt):
            g[i] += G[e, i]
    return J, g, g_q0


def ic_and_prior(q0, ic, y0, R0, theta, theta_ref, Rbar, g_th, g_q0):
    """½ Σ_e r0ᵀR0 r0 + ½ (θ − θ̄)ᵀR̄(θ − θ̄), gradients added in place (R0, R̄ symmetric)."""
    J = 0.0
    E, mi = y0.shape
    r0 = np.empty(mi)
    for e in range(E):
        for c in range(mi):
            r0[c] = q0[e, ic[c]] - y0[e, c]
        for c in range(mi):
            acc = 0.0
            for d in range(mi):
                acc += R0[c, d] * r0[d]
            J += 0.5 * r0[c] * acc
            g_q0[e, ic[c]] += acc
    p = theta.size
    dth = np.empty(p)
    for i in range(p):
        dth[i] = theta[i] - theta_ref[i]
    for i in range(p):
        acc = 0.0
        for j in range(p):
            acc += Rbar[i, j] * dth[j]
        J += 0.5 * dth[i] * acc
        g_th[i] += acc
    return J
'''

_CACHE: dict = {}


def _sym(W):
    """(W + Wᵀ)/2: the same quadratic form, and its gradient is W_sym r."""
    W = np.asarray(W, float)
    return np.ascontiguousarray(0.5 * (W + W.T))


_MODULE_HEAD = """# generated by shiftlab.adjoint.numba_kernel from a model's jaxpr: do not edit
import math

import numpy as np
from numba import njit, prange

_jit = njit(cache={cache}, fastmath=False, error_model="numpy")
"""

_MODULE_TAIL = """
rhs = _jit(rhs)
vjp = _jit(vjp)
ic_and_prior = _jit(ic_and_prior)
forward_backward = njit(cache={cache}, fastmath=False, error_model="numpy",
                        parallel={parallel})(forward_backward)
"""


def kernel_cache_dir():
    """Folder of the generated kernel modules and Numba's machine-code cache beside them:
    ``~/.cache/shiftlab/numba`` or ``SHIFTLAB_NUMBA_CACHE_DIR``; None (every process
    compiles, 5-13 s) when ``SHIFTLAB_NUMBA_CACHE=0``, when it cannot be made, or when
    another user could write it (:func:`shiftlab.cache.private_cache_dir`: what is in it
    runs, so it must be private).
    """
    from shiftlab.cache import private_cache_dir

    return private_cache_dir("numba")


def _write_if_changed(path: str, text: str) -> bool:
    """Make ``path`` hold exactly ``text`` (atomic replace); False if it cannot."""
    try:
        with open(path, encoding="utf-8") as f:
            if f.read() == text:
                return True
    except OSError:
        pass
    from shiftlab.atomic import write_bytes_atomic

    try:  # atomic: a concurrent process sees the old file or the new one
        write_bytes_atomic(path, text.encode("utf-8"))
    except OSError:
        return False
    return True


def _load_module(text: str, digest: str, path: str | None):
    """The generated module, its code compiled from ``text`` itself (never re-read from
    disk, no .pyc).  With ``path`` (a file that holds exactly ``text``) its functions
    carry that file name, so Numba can cache their machine code beside it."""
    import sys
    import types

    name = f"shiftlab_numba_{digest}"
    mod = types.ModuleType(name)
    if path is not None:
        mod.__file__ = path
        sys.modules[name] = mod  # Numba's cache rebuilds environments by module name
    code = compile(text, path or f"<shiftlab numba kernel {digest}>", "exec")
    exec(code, mod.__dict__)  # noqa: S102 - our generated source (see compile_kernel)
    return mod


def compile_kernel(model, parallel: bool = True):
    """(forward_backward, ic_and_prior) compiled for ``model`` (cached per model);
    ``parallel``: experiments spread over the CPU cores (numba ``prange``).

    The generated module is written to :func:`kernel_cache_dir` under the hash of its
    text, with Numba's ``cache=True``: a new process loads the machine code instead of
    compiling again (about 0.5 s instead of 5-13 s here; benchmarks/bench_scaling.py,
    tests/test_numba_adjoint.py).  Without a usable folder it compiles in memory.
    """
    key = (model, bool(parallel))
    if key in _CACHE:
        return _CACHE[key]
    import hashlib
    import os
    import sys

    import numba

    n, p, ni = model.n_states, model.n_params, model.n_inputs

    def vjp_fn(q, th, u, c):
        _, back = jax.vjp(lambda q_, th_: model.rhs(q_, th_, u), q, th)
        return back(c)

    # The source is ours: names we generate, primitives from a fixed table, literals
    # formatted by repr(float) / repr(int) - no user text reaches it.
    body = [_function_source("rhs", model.rhs, (n, p, ni), None),
            _function_source("vjp", vjp_fn, (n, p, ni, n),
                             [("out_q", "="), ("out_th", "+=")]), _DRIVER]

    def module_text(cache: bool) -> str:
        flags = dict(cache=cache, parallel=bool(parallel))
        return "\n\n".join([_MODULE_HEAD.format(**flags), *body,
                             _MODULE_TAIL.format(**flags)])

    stamp = f"{numba.__version__} {np.__version__} {sys.version}\n"
    folder = kernel_cache_dir()
    text = module_text(cache=folder is not None)
    digest = hashlib.sha256((stamp + text).encode()).hexdigest()[:20]
    path = None if folder is None else os.path.join(folder, f"kernel_{digest}.py")
    if path is not None and not _write_if_changed(path, text):  # read-only folder
        path, text = None, module_text(cache=False)
    mod = _load_module(text, digest, path)
    _CACHE[key] = (mod.forward_backward, mod.ic_and_prior)
    return _CACHE[key]


class NumbaAdjoint:
    """Adjoint strategy: the discrete adjoint as one generated Numba loop.

    ``OutputErrorCost(..., adjoint=NumbaAdjoint())`` or ``cost.with_adjoint(...)``
    (``substeps=1``): its ``value_and_grad(theta, q0)`` then returns the same (J, DJ/Dθ,
    DJ/Dq0) as :class:`DiscreteAdjoint` (to rounding); ``value`` stays the JAX forward.
    The first call for a model compiles (5-13 s here, most of it Numba's parallel loop);
    the machine code is cached on disk (:func:`kernel_cache_dir`), so later processes
    load it in about 0.5 s.  Measured on the standard problem
    (docs/benchmarks.md): 0.88-0.91× the JAX forward cost, 0.78-0.88× the hand-written
    Numba adjoint's time with 2 cores, on par with it on one.
    """

    name = "numba"
    host_kernel = True  # TrajectoryCost calls value_and_grad(cost, θ, q0) outside jit

    def __init__(self, parallel: bool = True):
        #: spread the experiments over the cores (numba prange); False: one core
        self.parallel = bool(parallel)

    def value_and_grad(self, cost, theta, q0):
        from shiftlab.adjoint.terms import Select
        from shiftlab.models.base import TURBINE_SPEED_EPS

        spec, d = cost.spec, cost.data
        if spec.substeps != 1 or not isinstance(spec.output, Select):
            raise ModelError("NumbaAdjoint supports OutputErrorCost with substeps = 1")
        model = spec.model
        fb, ic_prior = compile_kernel(model, self.parallel)
        th = np.ascontiguousarray(theta, float)
        q0 = np.asarray(q0, float)
        if q0.shape != (d.u.shape[0], model.n_states) or not q0.flags.c_contiguous:
            q0 = np.ascontiguousarray(np.broadcast_to(q0, (d.u.shape[0], model.n_states)))
        vi = (model.state_names.index("turbine_speed")
              if "turbine_speed" in model.state_names else -1)
        cached = getattr(cost, "_numba_arrays", None)
        if cached is None or cached[0] is not d:  # host copies of the data, once
            cached = (d, (np.asarray(d.u), np.asarray(d.y), np.asarray(d.h), np.asarray(d.w),
                          np.asarray(spec.output.idx, np.int64), _sym(d.Q), _sym(d.R0),
                          _sym(d.Rbar), np.ascontiguousarray(d.y0, float),
                          np.asarray(d.theta_ref, float), np.asarray(spec.ic_idx, np.int64)))
            cost._numba_arrays = cached
        u, y, h, w, idx, Qs, R0, Rb, y0, th_ref, ic = cached[1]
        J, g_th, g_q0 = fb(th, q0, u, y, h, w, idx, Qs, vi, TURBINE_SPEED_EPS)
        if not np.isfinite(J):
            return np.inf, np.zeros_like(th), np.zeros_like(q0)
        J += ic_prior(q0, ic, y0, R0, th, th_ref, Rb, g_th, g_q0)
        return float(J), g_th, g_q0

"""The identification optimizers side by side (issue 4: "choose the default by measurement").

    python benchmarks/bench_optimizers.py [--max-iter N] [--ensemble]

Every optimizer :func:`shiftlab.identify.fit` accepts, from the same equation-error start on
the same problem, with the same iteration limit, in one process: Gauss-Newton/LM (with
geodesic acceleration, the default on one shift, and without, the default on an
ensemble), L-BFGS-B, Polak-Ribière CG and steepest descent (the paper's), and, as peers,
``scipy.optimize.least_squares`` (``trf`` and ``dogbox``, ``x_scale="jac"``) on the same
weighted residuals with the same exact Jacobian, so the comparison is of the methods, not
of the derivatives.  Cases: the paper's Fig. 2 fit (TorqueConverter, 10 plant shifts, the
default per-shift gains; validated on shift_010) and Fig. 3 fit (Combined, one plant
shift); ``--ensemble`` adds experiment 4 (Combined, 10 shifts, validated on shift_010).
Times are of the optimization only, every program compiled beforehand.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np
from scipy.optimize import least_squares

from shiftlab import plant
from shiftlab.identify import (
    LBFGSB,
    GaussNewton,
    IdentificationProblem,
    NonlinearCG,
    SteepestDescent,
    fit,
)
from shiftlab.identify.optimizers import OptimizeResult, Status
from shiftlab.models import Combined, TorqueConverter


class SciPyLeastSquares(GaussNewton):
    """Peer: ``scipy.optimize.least_squares`` on the residuals and exact Jacobian that
    Gauss-Newton uses (a subclass only so that fit() hands it ``residuals``).  An invalid
    trial point gets large finite residuals (its trust region then shrinks)."""

    method: str = "trf"

    def __init__(self, method="trf", max_iter=200):
        super().__init__(max_iter=max_iter)
        self.method = method
        self.name = f"least_squares {method}"

    def minimize(self, fun, fun_grad, x0, bounds=None, callback=None, residuals=None, **_):
        last = {}

        def both(x):  # SciPy asks for r and J separately at the same x
            key = x.tobytes()
            if key not in last:
                last.clear()
                last[key] = tuple(np.asarray(a) for a in residuals(x))
            return last[key]

        def r_of(x):
            r = both(x)[0]
            return r if np.all(np.isfinite(r)) else np.full_like(r, 1e3)

        t0 = time.perf_counter()
        s = least_squares(r_of, x0, jac=lambda x: both(x)[1], method=self.method,
                          x_scale="jac", bounds=bounds if bounds is not None else (-np.inf,
                                                                                     np.inf),
                          max_nfev=2 * self.max_iter, ftol=1e-10, xtol=1e-10, gtol=1e-10)
        f = 0.5 * float(s.fun @ s.fun)
        status = Status.CONVERGED if s.status > 0 else Status.MAX_ITER
        return OptimizeResult(s.x, f, s.grad, int(s.njev or 0), int(s.nfev), int(s.njev or 0),
                              status, str(s.message), [f], [float(np.linalg.norm(s.grad))],
                              time.perf_counter() - t0)


def optimizers(max_iter):
    return [("gauss-newton, geodesic (default on 1 shift)",
             lambda: GaussNewton(max_iter=max_iter)),
            ("gauss-newton, geodesic=False (default on 2+ shifts)",
             lambda: GaussNewton(max_iter=max_iter, geodesic=False)),
            ("lbfgsb", lambda: LBFGSB(max_iter=max_iter)),
            ("cg (paper)", lambda: NonlinearCG(max_iter=max_iter)),
            ("steepest (paper)", lambda: SteepestDescent(max_iter=max_iter)),
            ("peer: least_squares trf", lambda: SciPyLeastSquares("trf", max_iter)),
            ("peer: least_squares dogbox", lambda: SciPyLeastSquares("dogbox", max_iter))]


def cases(ensemble=False):
    ex = plant.ensemble(11, seed=0)
    out = [("Fig. 2: TorqueConverter, 10 plant shifts",
            IdentificationProblem(TorqueConverter(), ex[:10]), ex[10]),
           ("Fig. 3: Combined, 1 plant shift", IdentificationProblem(Combined(), ex[:1]), None)]
    if ensemble:
        out.append(("Experiment 4: Combined, 10 plant shifts",
                    IdentificationProblem(Combined(), ex[:10]), ex[10]))
    return out


def _median_fit(metrics) -> np.ndarray:
    return np.median([[m["fit"] for m in d.values()] for d in metrics.values()], axis=0)


def run(max_iter=200, ensemble=False) -> list[tuple[str, list[dict]]]:
    """Per case, one row per optimizer: J, iterations, evaluations, optimize seconds,
    status, training (median over shifts) and validation fit per channel."""
    warnings.simplefilter("ignore")
    out = []
    for title, prob, va in cases(ensemble):
        rows = []
        for name, make in optimizers(max_iter):
            o = make()
            o.max_iter = 1  # compile this optimizer's programs (untimed)
            fit(prob, optimizer=o, covariance=False, train_validated=False)
            r = fit(prob, optimizer=make(), covariance=False, train_validated=False,
                    validate=[va] if va is not None else ())
            rows.append(dict(name=name, J=r.cost, it=r.iterations, nfev=r.nfev,
                             s=r.timings["optimize_s"], status=r.status,
                             train=_median_fit(r.metrics["train"]),
                             val=(_median_fit(r.metrics["validate"]) if va is not None
                                  else None), channels=list(r.measured)))
        out.append((title, rows))
    return out


def table(results, max_iter) -> str:
    lines = [f"every optimizer from the equation-error start, at most {max_iter} iterations "
             "(least_squares: 2× as many evaluations); J: the fit's final objective (data "
             "cost + priors + stability penalty); × GN: J or time over the geodesic "
             "Gauss-Newton's; s: "
             "optimization only (compiled); fit: NRMSE %, median over the training shifts, "
             "and on held-out shift_010 (gain calibrated on its pre-command window)"]
    for title, rows in results:
        base = rows[0]
        ch = ", ".join(c.replace("_speed", "").replace("_torque", " torque")
                       for c in base["channels"])
        lines += ["", f"### {title}", "",
                  f"| optimizer | iterations | evaluations | J | J × GN | s | s × GN | status "
                  f"| training fit % ({ch}) | validation fit % |",
                  "|---|---:|---:|---:|---:|---:|---:|---|---|---|"]
        for r in rows:
            val = "-" if r["val"] is None else " / ".join(f"{v:.1f}" for v in r["val"])
            lines.append(
                f"| {r['name']} | {r['it']} | {r['nfev']} | {r['J']:.4g} | "
                f"{r['J'] / base['J']:.2f} | {r['s']:.2f} | {r['s'] / base['s']:.2f} | "
                f"{r['status']} | {' / '.join(f'{v:.1f}' for v in r['train'])} | {val} |")
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    n = int(argv[argv.index("--max-iter") + 1]) if "--max-iter" in argv else 200
    print(table(run(n, "--ensemble" in argv), n))


if __name__ == "__main__":
    main()

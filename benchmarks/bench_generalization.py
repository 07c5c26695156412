"""Which Gauss-Newton steps generalize: geodesic vs plain LM on several plant ensembles.

    python benchmarks/bench_generalization.py [--seeds 0,1,2,3] [--offgoing capacity,load_share]

Per plant ensemble seed: ``Combined`` fitted on shifts 0-9 of ``plant.ensemble(20, seed)``
with the package defaults (per-shift gains estimated jointly, 200 iterations) once with
geodesic steps and once with plain Levenberg-Marquardt steps, then validated on shifts
10-19 by the validation protocol (q0 from the first samples, the gain calibrated on the
pre-command window).  Prints a Markdown table: the fit's objective J, the training fit's
median and the held-out shifts' median (min) NRMSE % per channel.  This is the measurement
behind ``geodesic = "auto"`` (:func:`shiftlab.identify.optimizers.resolve_geodesic`).
About 20 s per fit on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from shiftlab import plant
from shiftlab.identify import GaussNewton, IdentificationProblem, fit, validation
from shiftlab.models import Combined, combined_options


def one(seed: int, offgoing: str, geodesic: bool) -> dict:
    """One fit on shifts 0-9 of the seed's ensemble, validated on shifts 10-19."""
    ex = plant.ensemble(20, seed=seed)
    prob = IdentificationProblem(Combined(**combined_options(offgoing)), ex[:10])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, optimizer=GaussNewton(max_iter=200, geodesic=geodesic),
                covariance=False, train_validated=False)
        v = validation(prob, r.theta_vector(), ex[10:])
    held = np.array([[m["fit"] for m in d.values()] for d in v["metrics"].values()])
    train = np.array([list(d.values()) for d in r.fit["train"].values()])
    return dict(J=r.cost, it=r.iterations, train=np.median(train, 0),
                median=np.median(held, 0), min=held.min(0))


def _pcts(a) -> str:
    return " / ".join(f"{x:.1f}" for x in a)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--offgoing", default="capacity,load_share")
    a = ap.parse_args(argv)
    print("| seed | off-going input | steps | J | iterations | training median | "
          "held-out 10-19: median (min) |")
    print("|---:|---|---|---:|---:|---|---|")
    for seed in (int(s) for s in a.seeds.split(",")):
        for og in a.offgoing.split(","):
            for geo in (True, False):
                r = one(seed, og, geo)
                print(f"| {seed} | {og} | {'geodesic' if geo else 'plain'} | {r['J']:.4g} | "
                      f"{r['it']} | {_pcts(r['train'])} | {_pcts(r['median'])} "
                      f"({_pcts(r['min'])}) |", flush=True)


if __name__ == "__main__":
    main()

"""The whole job end to end, as ``shiftlab demo`` runs it (no data files needed).

plant ensemble -> identify TorqueConverter (18 θ, ensemble) and Combined (38 θ, one shift)
-> validate on held-out shifts -> optimize the feedforward on the identified Combined
model -> evaluate baseline vs optimized on plant variations -> figures + HTML report.
Each step writes into its own sub-folder of ``out`` exactly what the matching CLI
command writes, so every artefact can be reproduced or continued step by step.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from shiftlab.atomic import write_json_atomic
from shiftlab.config import RunConfig, load_config


def _save_fig(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def run_demo(out, config: RunConfig | None = None,
             step: Callable[[str], None] = lambda s: None) -> dict:
    """Run the pipeline into folder ``out``; returns a summary dict (also summary.json).

    ``step(description)`` is called as each step starts (progress display).
    """
    import dataclasses

    import numpy as np

    from shiftlab import plant
    from shiftlab.control.api import evaluate_file
    from shiftlab.control.export import export_calibration
    from shiftlab.control.optimize import ControlResult, optimize_control
    from shiftlab.control.problem import ShiftControlProblem
    from shiftlab.data import write_experiment
    from shiftlab.identify.api import identify_experiments
    from shiftlab.report.figures import plot_experiment
    from shiftlab.report.html import write_report

    cfg = config or load_config(None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    demo, ident = cfg.demo, cfg.identify
    timings: dict[str, float] = {}
    summary: dict = {"timings_s": timings}

    def timed(name):
        class _T:
            def __enter__(self):
                step(name)
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timings[name] = round(time.perf_counter() - self.t0, 2)

        return _T()

    if cfg.path is not None:
        (out / "config.toml").write_text(Path(cfg.path).read_text())
    else:
        from shiftlab.config import example_config

        (out / "config.toml").write_text(example_config())

    # 1. data -------------------------------------------------------------------------
    with timed("plant ensemble"):
        n = demo.train + demo.validate
        shifts = plant.ensemble(n, seed=demo.seed)
        data_dir = out / "data"
        data_dir.mkdir(exist_ok=True)
        for e in shifts:
            write_experiment(e, data_dir / f"{e.name}.csv", overwrite=True)
        train, val = shifts[: demo.train], shifts[demo.train:]
        rows = [{"shift": e.name, "role": "train" if i < demo.train else "validate",
                 "samples": e.time.size, "duration_s": float(e.time[-1] - e.time[0]),
                 "engine_speed_rpm_start": float(e["engine_speed_rpm"][0]),
                 "propshaft_torque_Nm_start": float(e["propshaft_torque_Nm"][0])}
                for i, e in enumerate(shifts)]
        write_json_atomic(out / "data_summary.json", {"shifts": rows, "seed": demo.seed})
        _save_fig(plot_experiment(shifts[:10]), out / "data_ensemble.png")

    # 2. identification: torque converter on the ensemble (paper Fig. 2) ----------------
    with timed("identify torque converter (18 parameters, ensemble)"):
        opts18 = dataclasses.replace(ident, model="torque-converter", offgoing="capacity")
        tc = identify_experiments(train, val, opts18)
        d = tc.save(out / "identify_torque_converter").parent
        summary["torque_converter"] = {"fit": tc.fit, "status": tc.status}
        _figures_identify(tc, train, val, d)

    # 3. identification: combined model on one shift (paper Fig. 3) ---------------------
    with timed("identify combined model (38 parameters, one shift)"):
        cb = identify_experiments(train[:1], val, dataclasses.replace(ident, model="combined"))
        d38 = cb.save(out / "identify_combined").parent
        summary["combined"] = {"fit": cb.fit, "status": cb.status}
        _figures_identify(cb, train[:1], val, d38)

    # 4. feedforward optimization on the identified combined model (Figs. 4-5) ----------
    with timed("optimize feedforward"):
        copts = dataclasses.replace(cfg.control, plant_robust=demo.plant_robust)
        cres = optimize_control(ShiftControlProblem(cb.to_dict(), train[0], copts))
        cdir = out / "control"
        cdir.mkdir(exist_ok=True)
        cres.fit_source = str(d38 / "result.json")
        cres.shift_source = str(data_dir / f"{train[0].name}.csv")
        cres.save(cdir)
        export_calibration(cres, cdir)
        _figures_control(cres, train[0], cdir)
        summary["control"] = {"cost_initial": cres.cost_initial,
                              "cost_final": cres.cost_final, "status": cres.status}

    # 5. evaluation on plant variations -------------------------------------------------
    with timed("evaluate on the plant"):
        ev_opts = cfg.evaluate
        ev = evaluate_file(cdir / "control.json", ev_opts.shifts, ev_opts.seed)
        edir = out / "evaluate"
        edir.mkdir(exist_ok=True)
        write_json_atomic(edir / "evaluation.json", ev)
        _figures_evaluation(ControlResult.load(cdir / "control.json"), edir)
        summary["evaluation"] = {k: ev[k]["mean"] for k in ("baseline", "optimized")}

    # 6. report -------------------------------------------------------------------------
    with timed("report"):
        write_json_atomic(out / "summary.json", json.loads(json.dumps(summary, default=float)))
        report = write_report(out, title="shiftlab demo: 1-2 upshift, identification and "
                                         "feedforward optimization")
    summary["report"] = str(report)
    summary["config"] = {k: dataclasses.asdict(v) for k, v in cfg.sections.items()}
    summary["total_s"] = round(sum(timings.values()), 2)
    write_json_atomic(out / "summary.json",
                      json.loads(json.dumps(summary, default=lambda o: np.asarray(o).tolist())))
    return summary


def _figures_identify(res, train, val, folder: Path):
    """Paper Fig. 2 (ensemble) / Fig. 3 (one shift) equivalents and the convergence plot."""
    from shiftlab.identify import plots

    plots.save_figures(res, train, val, folder)


def _figures_control(res, shift, folder: Path):
    from shiftlab.control import plots

    plots.save_figures(res, shift, folder)


def _figures_evaluation(res, folder: Path):
    import warnings

    from shiftlab.control import plots
    from shiftlab.control.plant_eval import to_commands
    from shiftlab.plant import simulate_shift

    try:
        base = [simulate_shift()]
        opt = [simulate_shift(commands=to_commands(res))]
        _save_fig(plots.plot_plant_comparison(base, opt), folder / "plant_before_after.png")
    except Exception as e:  # noqa: BLE001 - a figure must not fail the run; say so
        warnings.warn(f"plant before/after figure not written: {e}", stacklevel=2)

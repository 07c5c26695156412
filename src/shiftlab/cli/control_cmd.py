"""``shiftlab optimize`` and ``shiftlab evaluate``: feedforward control of the 1-2 upshift."""

from __future__ import annotations

from pathlib import Path

import typer

from shiftlab.cli.common import (
    emit,
    handle_errors,
    prepare_out,
    resolve_out,
    write_json_atomic,
)
from shiftlab.errors import ConfigError


@handle_errors
def optimize(
    fit: list[Path] = typer.Option(
        ..., "--fit", help="identification result.json (combined θ); several: the robust "
        "mean cost over those models (one shared profile)"),
    shift: Path = typer.Option(..., "--shift", help="measured shift file (CSV/Parquet)"),
    out: Path = typer.Option(None, "--out", help="output folder (control.*, checkpoint.*); "
                             "default: the --resume folder"),
    config: Path = typer.Option(None, "--config",
                                help="TOML file: its \\[control] section, and \\[data] "
                                     "(channel names, units, rate_hz) as `import` reads it"),
    resume: Path = typer.Option(None, "--resume",
                                help="continue the interrupted run whose --out was DIR "
                                     "(same --fit, --shift and config)"),
    force: bool = typer.Option(False, "--force", help="overwrite existing files"),
    json_out: bool = typer.Option(False, "--json", help="print a JSON summary on stdout"),
):
    """Optimize the feedforward controls on an identified model (paper §4).

    With several fits (`--fit A B ...`, the robust option) on their mean cost; with
    `\\[control] plant_robust = true` it then tunes the phase-structured feedforward on
    the mean cost over truth-plant variations (what `shiftlab demo` does)."""
    from shiftlab.control.api import optimize_files
    from shiftlab.control.plant_eval import baseline_description

    out = prepare_out(resolve_out(out, resume), force, ("control.json",))
    res, files = optimize_files(fit, shift, out, config, resume=resume)
    summary = {"cost_initial": res.cost_initial, "cost_final": res.cost_final,
               "iterations": res.iterations, "status": res.status,
               "plant_tune": res.plant_tune, "files": [str(f) for f in files],
               "baseline": baseline_description(res)}
    pt = res.plant_tune
    tuned = (f"; plant-robust feedforward (start {pt['start']}): mean cost over "
             f"{pt['shifts']} plant variations {pt['cost_initial']:.4g} -> "
             f"{pt['cost_final']:.4g} ({pt.get('status', '?')}); the calibration table "
             "is that feedforward on the "
             "reference plant (its calibration shape and engine map), whatever the shift's "
             "level: Figs. 4-5 show the model optimum it started from" if pt else "")
    emit(summary, json_out, lambda: typer.echo(
        f"model optimum: J {res.cost_initial:.4g} -> {res.cost_final:.4g} in "
        f"{res.iterations} iterations "
        f"({res.status}){tuned}; fill and off-going pressure kept from "
        f"{baseline_description(res)}; "
        f"wrote {out / 'control.json'}"))


@handle_errors
def evaluate(
    control: Path = typer.Option(..., "--control", help="control.json from `optimize`"),
    shifts: int = typer.Option(None, "--shifts", help="number of plant variations "
                               "(default: \\[evaluate] shifts of --config, else 20)"),
    seed: int = typer.Option(None, "--seed", help="random seed of the variations (default: "
                             "\\[evaluate] seed of --config, else 1, as the demo)"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    config: Path = typer.Option(None, "--config", help="TOML file: its \\[evaluate] section"),
    force: bool = typer.Option(False, "--force", help="overwrite existing files"),
    json_out: bool = typer.Option(False, "--json", help="print a JSON summary on stdout"),
):
    """Run baseline and optimized commands on SHIFTS plant variations; compare metrics."""
    from shiftlab.config import EvaluateOptions, load_section
    from shiftlab.control.optimize import ControlResult
    from shiftlab.control.plant_eval import EVAL_METRICS, evaluate_result, worse_metrics
    from shiftlab.metrics.shift_quality import SHARE_METRICS

    for flag, v in (("--shifts", shifts), ("--seed", seed)):  # named as the flags
        if v is not None and v < (1 if flag == "--shifts" else 0):
            raise ConfigError(f"{flag} must be >= {1 if flag == '--shifts' else 0}, got {v}")
    over = {k: v for k, v in (("shifts", shifts), ("seed", seed)) if v is not None}
    ev_opts = load_section(config, "evaluate", EvaluateOptions, overrides=over)
    shifts, seed = ev_opts.shifts, ev_opts.seed
    res = ControlResult.load(control)  # a control.json or the optimize --out folder
    out = prepare_out(out, force, ("evaluation.json", "plant_comparison.png"))
    ev = evaluate_result(res, n_shifts=shifts, seed=seed, keep_trajectories=True)
    trajs = {k: ev[k].pop("trajectories") for k in ("baseline", "optimized")}
    ev["shifts"], ev["seed"] = shifts, seed
    write_json_atomic(out / "evaluation.json", ev)
    from shiftlab.control.plots import plot_plant_comparison
    from shiftlab.report.figures import save_figures

    save_figures([("plant_comparison.png", lambda: plot_plant_comparison(
        trajs["baseline"][:10], trajs["optimized"][:10]))], out)  # the first 10 variations
    summary = {k: {"baseline": ev["baseline"]["mean"][k], "optimized": ev["optimized"]["mean"][k],
                   "change_pct": ev["change_pct"][k]} for k in EVAL_METRICS}

    # flare and tie-up are per-shift yes/no: their means are shares of the variations
    shares = {k: {"baseline": ev["baseline"]["mean"].get(k),
                  "optimized": ev["optimized"]["mean"].get(k)} for k in SHARE_METRICS}
    # every metric is better lower: one more than 5 % up is named, not left to be spotted
    worse = worse_metrics(ev["change_pct"])
    n_paired = ev["optimized"]["n_paired"]
    failed = [f"{label} on variation {d['shift']}: {d['error']}"
              for label in ("baseline", "optimized") for d in ev[label]["per_shift"]
              if "error" in d]

    def human():
        for k, v in summary.items():
            b, o, c = v["baseline"], v["optimized"], v["change_pct"]
            fmt = lambda x: "nan" if x is None else f"{x:.4g}"  # noqa: E731
            typer.echo(f"{k:18s} baseline {fmt(b):>9s}  optimized {fmt(o):>9s}  "
                       f"({fmt(c)} %)")
        pct = lambda x: "nan" if x is None else f"{100 * x:.0f} %"  # noqa: E731
        typer.echo("shifts with a " + ", with a ".join(
            f"{k.replace('_', '-')}: baseline {pct(v['baseline'])}, optimized "
            f"{pct(v['optimized'])}" for k, v in shares.items()))
        typer.echo(f"baseline: {ev['baseline_calibration']}")
        op = ev["operating_point"]
        typer.echo(f"plant variations at {op['throttle_pct']:.3g} % throttle, shift at "
                   f"{op['shift_speed_kmh']:.3g} km/h ({op['source']})")
        if failed:
            n_bad = shifts - n_paired
            typer.echo(f"warning: {n_bad} of {shifts} plant variations did not simulate "
                       f"({'; '.join(failed[:3])}{'; ...' if len(failed) > 3 else ''}); the "
                       f"means are over the {n_paired} both command sets ran on "
                       "(evaluation.json has each variation)", err=True)
        if worse:
            why = ("a plant-tuned feedforward was tuned at the plant's default operating "
                   "point" if res.feedforward else
                   "a model-based optimum need not transfer")
            typer.echo(f"warning: the optimized profile is worse than the baseline on the "
                       f"plant in {', '.join(worse)} (mean over {n_paired} variations); "
                       f"{why}: see docs/control_results.md")
        typer.echo(f"wrote {out / 'evaluation.json'} and {out / 'plant_comparison.png'}")

    emit({"metrics": summary, "shares": shares, "worse": worse, "n_paired": n_paired,
          "failed": failed,
          "baseline": ev["baseline_calibration"], "operating_point": ev["operating_point"],
          "file": str(out / "evaluation.json")},
         json_out, human)


def register(app: typer.Typer) -> None:
    app.command("optimize")(optimize)
    app.command("evaluate")(evaluate)

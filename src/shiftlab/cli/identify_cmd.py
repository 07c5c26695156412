"""``shiftlab identify``: fit a model to shift files, validate on held-out ones."""

from __future__ import annotations

from pathlib import Path

import typer

from shiftlab.cli.common import emit, handle_errors, resolve_out


@handle_errors
def identify(
    model: str = typer.Option(None, "--model",
                              help="torque-converter (eq. 3, 18 θ; the default) or combined "
                                   "(eqs. 3&4, 38 θ)"),
    train: list[Path] = typer.Option(..., "--train", help="training shift files"),
    validate: list[Path] = typer.Option([], "--validate", help="held-out shift files"),
    out: Path = typer.Option(None, "--out", help="output folder (result.json, result.npz, "
                             "checkpoint.*); default: the --resume folder"),
    config: Path = typer.Option(None, "--config",
                                help="TOML file: its \\[identify] section, and \\[data] "
                                     "(channel names, units, rate_hz) as `import` reads "
                                     "it"),
    optimizer: str = typer.Option(None, "--optimizer",
                                  help="lbfgsb, cg, steepest or gauss-newton"),
    max_iter: int = typer.Option(None, "--max-iter", help="iteration limit"),
    geodesic: bool = typer.Option(None, "--geodesic/--no-geodesic",
                                  help="gauss-newton: steps with geodesic acceleration "
                                       "or plain Levenberg-Marquardt (default: geodesic "
                                       "for one training file, plain for several)"),
    offgoing: str = typer.Option(None, "--offgoing",
                                 help="combined: the off-going clutch input, capacity "
                                      "(pressure x gain, the paper's) or load_share (the "
                                      "torque it transmits)"),
    nuisance_fit: str = typer.Option(None, "--nuisance-fit",
                                     help="how training sets the per-shift engine-torque "
                                          "gains: joint (estimated with θ) or pre_window "
                                          "(calibrated on each shift's pre-command window, "
                                          "as validation does)"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing result"),
    resume: Path = typer.Option(None, "--resume",
                                help="continue the interrupted run whose --out was DIR "
                                     "(same --train files and options)"),
    scheduler: str = typer.Option(None, "--scheduler",
                                  help="compute the ensemble cost on Dask: ADDRESS or local:N"),
    profile: bool = typer.Option(False, "--profile-ci",
                                 help="also profile-likelihood 95 % CIs of every free θ "
                                      "(a few refits per bound)"),
    json_out: bool = typer.Option(False, "--json", help="print the result JSON on stdout"),
):
    """Identify MODEL's parameters from TRAIN shifts; report fit on VALIDATE shifts."""
    import dataclasses

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from shiftlab.cli.common import prepare_out
    from shiftlab.config import DataOptions, load_section
    from shiftlab.identify.api import identify_files
    from shiftlab.identify.options import IdentifyOptions

    data = load_section(config, "data", DataOptions)  # names, units, rate: as import
    # the flags given (None: not given, so the file's or the options' default stands)
    # over the file, checked together (`offgoing` in the file with --model)
    flags = {"model": model, "optimizer": optimizer, "max_iter": max_iter,
             "geodesic": geodesic, "offgoing": offgoing, "nuisance_fit": nuisance_fit}
    over = {k: v for k, v in flags.items() if v is not None}
    opts = load_section(config, "identify", IdentifyOptions, overrides=over)
    if profile and not opts.profile_ci:  # a config's name list stays as it is
        opts = dataclasses.replace(opts, profile_ci=True)
    out = resolve_out(out, resume)
    prepare_out(out, force, ("result.json",))
    prog = Progress(TextColumn("[bold]identify[/] {task.description}"), BarColumn(),
                    TextColumn("it {task.completed:.0f}/{task.total:.0f}  J={task.fields[J]}"),
                    TimeElapsedColumn(), disable=json_out, transient=True)
    task = prog.add_task(f"{opts.model} on {len(train)} shifts", total=opts.max_iter, J="-")
    shown = []  # the bar appears with the first iteration: an input error stays one line

    def cb(it, J, g):
        if not shown:
            prog.start()
            shown.append(True)
        prog.update(task, completed=it, J=f"{J:.4g}")

    try:
        import warnings

        with warnings.catch_warnings():  # the summary prints the warnings itself
            warnings.simplefilter("ignore")
            import contextlib

            from shiftlab.distributed import make_backend

            ctx = make_backend(scheduler) if scheduler else contextlib.nullcontext()
            with ctx as backend:
                res = identify_files(train, validate, out, opts, callback=cb, force=True,
                                     resume=resume, backend=backend,
                                     **data.loader_args())
    finally:
        if shown:
            prog.stop()
    payload = res.to_dict()
    emit(payload, json_out, lambda: _print_summary(res, out))


def _print_summary(res, out):
    """Tables and warnings; every text not ours is escaped (rich reads "[...]" as
    markup: a file name or a message with "[identify]" in it would lose that part)."""
    from rich.markup import escape
    from rich.table import Table

    from shiftlab.cli.common import console

    t = Table(title=escape(f"{res.model}{res.structure_label()}: {res.status} after "
                           f"{res.iterations} iterations, J {res.cost_start:.4g} -> "
                           f"{res.cost:.4g}"))
    for c in ("split", "shift", "channel", "fit %", "RMSE"):
        t.add_column(c, justify="right" if c in ("fit %", "RMSE") else "left")
    from shiftlab.identify.api import summary_rows

    for split, shift, ch, f, r, unit in summary_rows(res):
        t.add_row(split, escape(Path(shift).name), escape(ch), f"{f:.1f}",
                  escape(f"{r:.3g} {unit}"))
    console.print(t)
    if res.profile_ci:
        pt = Table(title="95 % confidence intervals: Gauss-Newton (linearized) and profile "
                         "likelihood")
        for c in ("parameter", "value", "linearized", "profile"):
            pt.add_column(c, justify="left" if c == "parameter" else "right")
        for k, v in res.profile_ci.items():
            lin = v["linearized"]
            why = v.get("why", [None, None])
            ends = [_profile_end(b, w) for b, w in zip(v["ci"], why, strict=True)]
            prof = escape(f"[{ends[0]}, {ends[1]}]")
            pt.add_row(escape(k), f"{res.theta[k]:.4g}",
                       escape(f"[{lin[0]:.4g}, {lin[1]:.4g}]") if len(lin) == 2 else "-",
                       prof)
        console.print(pt)
    for w in res.warnings:  # poorly identifiable parameters, unstable model, ...
        console.print(f"[yellow]warning:[/] {escape(w)}")
    console.print(f"wrote {escape(str(Path(out) / 'result.json'))}")


def _profile_end(bound, why) -> str:
    """One end of a profile interval for the summary table."""
    label = {"lower": "not at a minimum", "invalid": "no valid refit"}
    if why in label:
        return label[why]
    text = f"{bound:.4g}"
    return text + {"bound": " (bound)", "steps": " (approx.)",
                   "unbounded": " (unbounded)"}.get(why, "")


@handle_errors
def validate(
    fit: list[Path] = typer.Option(..., "--fit", help="the fit: result.json or the folder "
                                   "`identify --out` wrote"),
    validate: list[Path] = typer.Option(..., "--validate", help="held-out shift files"),
    out: Path = typer.Option(None, "--out", help="output folder (validation.json, one "
                             "figure per shift); default: print only"),
    config: Path = typer.Option(None, "--config",
                                help="TOML file: its \\[data] section (channel names, units, "
                                     "rate_hz) as `identify` reads it"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing validation"),
    json_out: bool = typer.Option(False, "--json", help="print the validation JSON on stdout"),
):
    """Validate an identified model on shifts it has not seen: each VALIDATE shift is
    simulated with the fit's θ from its first samples (its engine-torque gain calibrated
    on its pre-command window where the fit estimated gains), as `identify --validate`
    scores held-out shifts; NRMSE fit % and RMSE per channel."""
    from shiftlab.config import DataOptions, load_section
    from shiftlab.errors import ConfigError
    from shiftlab.identify.heldout import validate_files

    if len(fit) != 1:
        raise ConfigError(f"--fit takes one result, got {len(fit)}; validate each fit on "
                          "its own")
    data = load_section(config, "data", DataOptions)
    import warnings

    with warnings.catch_warnings():  # the summary prints the warnings itself
        warnings.simplefilter("ignore")
        v = validate_files(fit[0], validate, out, force=force, **data.loader_args())
    emit(v, json_out, lambda: _print_validation(v, out))


def _print_validation(v: dict, out) -> None:
    from rich.markup import escape
    from rich.table import Table

    from shiftlab.cli.common import console
    from shiftlab.identify.metrics import fit_text

    t = Table(title=escape(f"{v['model']} fit {v['fit']} ({v['fit_status']}) on "
                           f"{len(v['shifts'])} held-out shift(s)"))
    for c in ("shift", "channel", "fit %", "RMSE"):
        t.add_column(c, justify="right" if c in ("fit %", "RMSE") else "left")
    for shift, chans in v["metrics"].items():
        for c, m in chans.items():
            t.add_row(escape(shift), escape(c), fit_text(m["fit"]).replace(" %", ""),
                      escape(f"{m['rmse']:.3g} {m['unit']}"))
    console.print(t)
    if v["gains"]:  # each shift's, calibrated on its pre-command window
        said = ", ".join(f"{s} {g:.4g}" for s, gs in v["gains"].items() for g in gs.values())
        console.print(escape(f"engine-torque gains (pre-command window): {said}"))
    for w in v.get("notes", ()):
        console.print(f"note: {escape(w)}")
    for w in v["warnings"]:
        console.print(f"[yellow]warning:[/] {escape(w)}")
    if out is not None:
        console.print(f"wrote {escape(str(Path(out) / 'validation.json'))}")


def register(app):
    app.command("identify")(identify)
    app.command("validate")(validate)

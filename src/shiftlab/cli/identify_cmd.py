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


def register(app):
    app.command("identify")(identify)

"""``shiftlab import``: user logs (CSV, Parquet, MDF4) -> canonical shift files.

Channel names are mapped and units converted (``[data]`` section of the config, plus
built-in aliases), channels are resampled onto one grid with anti-alias filtering, and
long drive logs are cut into 1-2 upshift events (``--segment``) with a window before and
after each shift command.  The canonical files are what ``identify`` and ``optimize`` read.
"""

from __future__ import annotations

from pathlib import Path

import typer

from shiftlab.cli.common import (
    emit,
    handle_errors,
    output_names,
    prepare_out,
    refuse_existing,
)


@handle_errors
def import_logs(
    files: list[Path] = typer.Argument(..., help="log files, folders or glob patterns"),
    out: Path = typer.Option(..., "--out", help="output folder for canonical shift files"),
    config: Path = typer.Option(None, "--config", help="TOML config (\\[data] section)"),
    segment: bool = typer.Option(None, "--segment/--no-segment",
                                 help="cut 1-2 upshifts out of long logs"),
    before: float = typer.Option(None, "--before", help="window before the command \\[s]"),
    after: float = typer.Option(None, "--after", help="window after the command \\[s]"),
    rate: float = typer.Option(None, "--rate", help="resampling rate \\[Hz] (default 100)"),
    format: str = typer.Option("csv", "--format", help="csv or parquet"),
    force: bool = typer.Option(False, "--force", help="overwrite existing files"),
    json_out: bool = typer.Option(False, "--json", help="print a JSON summary"),
):
    """Convert logs to canonical shift files (one shift per file + JSON sidecar)."""
    import dataclasses
    import warnings

    from shiftlab.config import load_config
    from shiftlab.data import write_experiment
    from shiftlab.data.load import DEFAULT_RATE_HZ
    from shiftlab.data.segment import overlap_warnings
    from shiftlab.errors import ConfigError

    if format not in ("csv", "parquet"):
        raise ConfigError(f"--format must be `csv` or `parquet`, got `{format}`")
    opts = load_config(config).data
    if opts.rate_hz is None:  # import puts every log on one grid, 100 Hz unless told
        opts = dataclasses.replace(opts, rate_hz=DEFAULT_RATE_HZ)
    over = {k: v for k, v in (("segment", segment), ("before_s", before), ("after_s", after),
                              ("rate_hz", rate)) if v is not None}
    try:
        opts = dataclasses.replace(opts, **over)
    except ConfigError as e:  # name the flag the value came from
        msg = str(e)
        for key, flag in (("rate_hz", "--rate"), ("before_s", "--before"),
                          ("after_s", "--after")):
            if key in over:
                msg = msg.replace(f"`{key}`", f"{flag} (`{key}`)")
        raise ConfigError(msg) from None
    shifts, notes = [], []
    with warnings.catch_warnings(record=True) as caught:  # the loaders' (a placed command,
        warnings.simplefilter("always")  # a channel that ends the record): in --json too
        _read(files, opts, shifts, notes, window=before is not None or after is not None)
    notes[:0] = list(dict.fromkeys(str(w.message) for w in caught))
    names = output_names(shifts, format)  # before the folder is made or written to
    out = prepare_out(out, force)
    refuse_existing([out / n for n in names], force)
    written = [str(write_experiment(s, out / n, overwrite=force))
               for s, n in zip(shifts, names, strict=True)]
    said = notes + (overlap_warnings(shifts) if opts.segment else [])

    def human():
        for w in said:
            typer.echo(f"warning: {w}", err=True)
        typer.echo(f"wrote {len(written)} shift file(s) to {out}")

    emit({"files": written, "shifts": len(written), "warnings": said}, json_out, human)


def _read(files, opts, shifts: list, notes: list, window: bool = False) -> None:
    """The shifts of ``files`` (cut out of each log with ``opts.segment``) onto ``shifts``;
    what reading them left out or noticed onto ``notes``.  ``window`` (--before/--after
    given) without ``segment``: each file is cut to that window around its command."""
    from shiftlab.data import load_shift_files
    from shiftlab.data.io import expand_paths
    from shiftlab.data.load import SUFFIXES, load_log_stretches
    from shiftlab.data.segment import count_upshifts, segment_stretches, stretch_notes
    from shiftlab.errors import DataError

    if opts.segment:  # each log as its stretches between logging gaps, then its shifts
        for path in expand_paths([str(f) for f in files], SUFFIXES):
            parts = load_log_stretches(path, **opts.loader_args())
            found = segment_stretches(parts, before=opts.before_s, after=opts.after_s)
            if not found:
                where = (f" in its {len(parts)} stretches between logging gaps"
                         if "stretches" in parts[0].metadata else "")
                raise DataError(f"{path}: no 1-2 upshift found{where} (no gear 1->2 change, "
                                "no ratio change from 2.39 to 1.45); check the channel map"
                                + ("" if where else " or pass --no-segment"))
            notes += stretch_notes(path, parts)
            shifts += found
    else:
        for log in load_shift_files([str(f) for f in files], **opts.loader_args()):
            log.metadata.pop("command_time_located", None)  # the file's from now on
            n = count_upshifts(log)
            if n > 1:  # one file per shift is what identify and optimize take
                notes.append(f"{log.metadata.get('source', log.name)}: holds {n} 1-2 "
                             "upshifts, written as one file; pass --segment (or [data] "
                             "segment = true) to cut one file per shift")
            if window:  # the window asked for, around the file's one command
                tc = log.command_time
                cut = log.slice(tc - opts.before_s - 1e-6, tc + opts.after_s + 1e-6)
                if cut.time.size < 2:
                    raise DataError(f"{log.metadata.get('source', log.name)}: the window "
                                    f"{-opts.before_s:g}..{opts.after_s:g} s around its "
                                    f"command (t = {tc:.6g} s) holds no samples")
                short = [w for w, lack in (("before", cut.time[0] - (tc - opts.before_s)),
                                           ("after", (tc + opts.after_s) - cut.time[-1]))
                         if lack > 1.5 / float(opts.rate_hz)]
                if short:
                    notes.append(f"{log.metadata.get('source', log.name)}: its record ends "
                                 f"inside the window ({' and '.join(short)} the command): "
                                 "written as long as it is")
                log = cut
            shifts.append(log)


def register(app: typer.Typer) -> None:
    app.command("import")(import_logs)

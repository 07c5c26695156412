"""``shiftlab plant``: write a synthetic ensemble of 1-2 upshifts from the truth plant."""

from __future__ import annotations

from pathlib import Path

import typer

from shiftlab.cli.common import emit, handle_errors, prepare_out, refuse_existing
from shiftlab.errors import ConfigError


@handle_errors
def plant(
    shifts: int = typer.Option(11, "--shifts", help="number of shifts to simulate"),
    seed: int = typer.Option(0, "--seed", help="random seed (same seed -> identical files)"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    format: str = typer.Option("csv", "--format", help="csv or parquet"),
    rate: float = typer.Option(100.0, "--rate", help="sample rate [Hz] (100 or 1000)"),
    force: bool = typer.Option(False, "--force", help="overwrite existing files"),
    json_out: bool = typer.Option(False, "--json", help="print a JSON summary on stdout"),
):
    """Simulate SHIFTS plant shifts and write them in the canonical format."""
    from rich.progress import track

    from shiftlab.data import write_experiment
    from shiftlab.plant import ensemble

    if shifts < 1:
        raise ConfigError(f"--shifts must be >= 1, got {shifts}")
    if format not in ("csv", "parquet"):
        raise ConfigError(f"--format must be `csv` or `parquet`, got `{format}`")
    if rate <= 0:
        raise ConfigError(f"--rate must be positive [Hz], got {rate}")
    out = prepare_out(out, force)
    exps = ensemble(shifts, seed=seed, rate=rate)
    refuse_existing([out / f"{e.name}.{format}" for e in exps], force)
    paths = []
    for exp in track(exps, description="writing shifts", disable=json_out, transient=True):
        paths.append(write_experiment(exp, out / f"{exp.name}.{format}", overwrite=force))
    emit({"files": [str(p) for p in paths], "seed": seed, "rate_hz": rate}, json_out,
         lambda: typer.echo(f"wrote {len(paths)} shifts to {out}"))

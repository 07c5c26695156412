"""``shiftlab demo``, ``shiftlab report`` and ``shiftlab config``."""

from __future__ import annotations

from pathlib import Path

import typer

from shiftlab.cli.common import emit, handle_errors


@handle_errors
def report(
    run_dir: Path = typer.Argument(..., help="folder written by a shiftlab run"),
    json_out: bool = typer.Option(False, "--json", help="print a JSON summary on stdout"),
):
    """Write RUN_DIR/report.html: configuration, data, figures, fit and evaluation tables."""
    from shiftlab.report.html import write_report

    path = write_report(run_dir)
    emit({"report": str(path)}, json_out, lambda: typer.echo(f"wrote {path}"))


@handle_errors
def config(
    example: bool = typer.Option(False, "--example", help="print a commented example"),
    check: Path = typer.Option(None, "--check", help="validate this config file"),
    json_out: bool = typer.Option(False, "--json", help="print the parsed config as JSON"),
):
    """Print an example configuration (--example) or validate one (--check FILE)."""
    import dataclasses

    from shiftlab.config import example_config, load_config
    from shiftlab.errors import ConfigError

    if example:
        typer.echo(example_config())
        return
    if check is None:
        raise ConfigError("pass --example to print an example config or --check FILE to "
                          "validate one")
    cfg = load_config(check)
    emit({k: dataclasses.asdict(v) for k, v in cfg.sections.items()}, json_out,
         lambda: typer.echo(f"{check}: ok"))


def register(app: typer.Typer) -> None:
    from shiftlab.cli import demo_cmd

    app.command("demo")(demo_cmd.demo)
    app.command("report")(report)
    app.command("config")(config)

"""File-level entry points shared by the CLI and ``shiftlab demo``."""

from __future__ import annotations

from pathlib import Path

from shiftlab.config import load_section
from shiftlab.errors import ConfigError, DataError, SimulationError

from .export import export_calibration
from .optimize import ControlResult, optimize_control
from .problem import ControlOptions, ShiftControlProblem


def optimize_files(fit_path, shift_path, out, config=None, resume=None,
                   checkpoint: bool = True) -> tuple[ControlResult, list[Path]]:
    """Read result.json (one path, or several for the robust mean cost over their
    models) + a shift file, optimize, write control.json/.csv and the calibration (CSV +
    DCM) into ``out``; returns (result, written paths).

    ``out/checkpoint.{npz,json}`` is written atomically after every iteration (unless
    ``checkpoint=False``); ``resume`` (a folder holding one) continues that run - the
    fits, shift file and [control] options (except ``max_iter``) must be the same."""
    from shiftlab.cli.control_cmd import read_fit_json
    from shiftlab.data import load_shift_file

    from .problem import RobustControlProblem

    paths = [Path(p) for p in (fit_path if isinstance(fit_path, (list, tuple))
                               else [fit_path])]
    if not paths:
        raise ConfigError("no identification result; pass --fit DIR/result.json")
    fits = [read_fit_json(p) for p in paths]
    opts = load_section(config, "control", ControlOptions)
    exp = load_shift_file(shift_path)
    ck = state = None
    if checkpoint or resume is not None:
        import dataclasses

        from shiftlab.checkpoint import Checkpoint, fingerprint

        o = dataclasses.asdict(opts)
        o.pop("max_iter", None)
        fp = fingerprint("optimize", [*paths, shift_path], o)
        state = None if resume is None else Checkpoint(resume, fp).load()
        ck = Checkpoint(out, fp) if checkpoint else None
    problems = [ShiftControlProblem(f, exp, opts) for f in fits]
    problem = problems[0] if len(problems) == 1 else RobustControlProblem(problems)
    res = optimize_control(problem, checkpoint=ck, resume=state)
    res.fit_source = str(paths[0]) if len(paths) == 1 else [str(p) for p in paths]
    res.fits = [{"source": str(p), "theta": dict(f["theta"]),
                 "model_options": dict(f.get("model_options") or {})}
                for p, f in zip(paths, fits, strict=True)]
    res.shift_source = str(shift_path)
    res.baseline_commands, res.baseline_source = logged_baseline(exp, shift_path)
    out = Path(out)
    files = list(res.save(out))
    if res.status == "invalid_model_trajectory" and not res.feedforward:
        # the profiles drive the model out of its valid region: no commands to export
        raise SimulationError(
            f"{out / 'control.json'}: optimization ended with status {res.status} "
            f"({res.message.split('; ', 1)[-1]}); control.json is kept for diagnosis, no "
            "calibration was written; try fewer iterations ([control] max_iter), a fit with "
            "[identify] stability = \"all\", or [control] plant_robust = true")
    files += export_calibration(res, out)
    from .plots import save_figures

    files += save_figures(res, exp, out)  # Figs. 4-5, for the report
    return res, files


def logged_baseline(exp, path) -> tuple[dict, str]:
    """(pressure commands, source) of the shift's logged calibration - what the exported
    commands keep where the optimized profile replaces nothing (the on-coming fill, the
    off-going pressure) - or ({}, "") without command channels: the plant's nominal."""
    from shiftlab.plant import Commands

    if "commands" not in exp.metadata and not all(
            c in exp for c in ("offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar")):
        return {}, ""
    try:
        c = Commands.from_experiment(exp)
    except DataError as e:
        raise DataError(f"{path}: its logged pressure commands are unusable ({e}); fix "
                        "those channels or drop them (the plant's nominal calibration is "
                        "then the baseline)") from None
    pressures = Commands.from_arrays(c.time, c.offgoing_pressure_cmd_bar,
                                     c.oncoming_pressure_cmd_bar)
    what = "plant metadata" if "commands" in exp.metadata else "pressure-command channels"
    return pressures.to_dict(), f"{path} ({what})"


def evaluate_file(control_path, n_shifts=20, seed=0) -> dict:
    """evaluation dict (see :func:`shiftlab.control.plant_eval.evaluate_result`)."""
    from .plant_eval import evaluate_result

    return evaluate_result(ControlResult.load(control_path), n_shifts, seed)

"""File-level entry points shared by the CLI and ``shiftlab demo``."""

from __future__ import annotations

from pathlib import Path

from shiftlab.config import load_section

from .export import export_calibration
from .optimize import ControlResult, optimize_control
from .problem import ControlOptions, ShiftControlProblem


def optimize_files(fit_path, shift_path, out, config=None, resume=None,
                   checkpoint: bool = True) -> tuple[ControlResult, list[Path]]:
    """Read result.json + a shift file, optimize, write control.json/.csv and the
    calibration (CSV + DCM) into ``out``; returns (result, written paths).

    ``out/checkpoint.{npz,json}`` is written atomically after every iteration (unless
    ``checkpoint=False``); ``resume`` (a folder holding one) continues that run - the
    fit, shift file and [control] options (except ``max_iter``) must be the same."""
    from shiftlab.cli.control_cmd import read_fit_json
    from shiftlab.data import load_shift_file

    fit = read_fit_json(fit_path)
    opts = load_section(config, "control", ControlOptions)
    exp = load_shift_file(shift_path)
    ck = state = None
    if checkpoint or resume is not None:
        import dataclasses

        from shiftlab.checkpoint import Checkpoint, fingerprint

        o = dataclasses.asdict(opts)
        o.pop("max_iter", None)
        fp = fingerprint("optimize", [fit_path, shift_path], o)
        state = None if resume is None else Checkpoint(resume, fp).load()
        ck = Checkpoint(out, fp) if checkpoint else None
    res = optimize_control(ShiftControlProblem(fit, exp, opts), checkpoint=ck, resume=state)
    res.fit_source, res.shift_source = str(fit_path), str(shift_path)
    out = Path(out)
    files = [*res.save(out), *export_calibration(res, out)]
    return res, files


def evaluate_file(control_path, n_shifts=20, seed=0) -> dict:
    """evaluation dict (see :func:`shiftlab.control.plant_eval.evaluate_result`)."""
    from .plant_eval import evaluate_result

    return evaluate_result(ControlResult.load(control_path), n_shifts, seed)

"""File-level entry points shared by the CLI and ``shiftlab demo``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shiftlab.config import load_section
from shiftlab.errors import ConfigError, DataError, SimulationError

from .export import export_calibration
from .fits import fit_json_path, read_fit_json
from .optimize import ControlResult, optimize_control
from .problem import ControlOptions, ShiftControlProblem


def optimize_files(fit_path, shift_path, out, config=None, resume=None,
                   checkpoint: bool = True) -> tuple[ControlResult, list[Path]]:
    """Read result.json (one path, or several for the robust mean cost over their
    models) + a shift file, optimize, write control.json/.csv and the calibration (CSV +
    DCM) into ``out``; returns (result, written paths).

    ``config``'s [control] section sets the optimization and its [data] section reads the
    shift file, as ``import`` and ``identify`` read theirs.
    ``out/checkpoint.{npz,json}`` is written atomically after every iteration (unless
    ``checkpoint=False``); ``resume`` (a folder holding one) continues that run - the
    fits, shift file and [control] options (except ``max_iter``) must be the same."""
    from shiftlab.config import DataOptions
    from shiftlab.data import load_shift_file
    from shiftlab.data.load import loader_fingerprint
    from shiftlab.data.segment import refuse_drive_log

    from .problem import RobustControlProblem

    paths = [fit_json_path(p) for p in (fit_path if isinstance(fit_path, (list, tuple))
                                        else [fit_path])]
    if not paths:
        raise ConfigError("no identification result; pass --fit DIR/result.json")
    fits = [read_fit_json(p) for p in paths]
    opts = load_section(config, "control", ControlOptions)
    if Path(shift_path).is_dir():
        raise DataError(f"{shift_path}: is a folder; --shift takes one shift file, e.g. "
                        f"{Path(shift_path) / 'shift_000.csv'}")
    load = load_section(config, "data", DataOptions).loader_args()
    exp = load_shift_file(shift_path, **load)
    refuse_drive_log(exp, shift_path)  # its command would be the last shift's
    # the calibration the exported commands keep: checked before the optimization runs
    # (a plant-tuned feedforward keeps the plant's own, see plant_eval.baseline_commands)
    baseline = ({}, "") if opts.plant_robust else logged_baseline(exp, shift_path)
    ck = state = None
    if checkpoint or resume is not None:
        import dataclasses

        from shiftlab.checkpoint import Checkpoint, fingerprint

        o = dataclasses.asdict(opts)
        o.pop("max_iter", None)
        o.update(loader_fingerprint(load["channel_map"], load["rate"]))
        fp = fingerprint("optimize", [*paths, shift_path], o)
        state = None if resume is None else Checkpoint(resume, fp).load()
        ck = Checkpoint(out, fp).claim() if checkpoint else None
    problems = [ShiftControlProblem(f, exp, opts) for f in fits]
    problem = problems[0] if len(problems) == 1 else RobustControlProblem(problems)
    res = optimize_control(problem, checkpoint=ck, resume=state)
    res.fit_source = str(paths[0]) if len(paths) == 1 else [str(p) for p in paths]
    res.fits = [{"source": str(p), "theta": dict(f["theta"]),
                 "model_options": dict(f.get("model_options") or {})}
                for p, f in zip(paths, fits, strict=True)]
    res.shift_source = str(shift_path)
    record_setting(res, exp, opts, baseline)
    out = Path(out)
    files = list(res.save(out))
    if not res.has_commands:
        # the profiles drive the model out of its valid region: no commands to export,
        # and none of an earlier run in this folder left to be taken for this one's
        stale = [f.name for f in (out / n for n in EXPORTS) if f.is_file()]
        for name in stale:
            (out / name).unlink()
        raise SimulationError(
            f"{out / 'control.json'}: optimization ended with status {res.status} "
            f"({res.invalid_reason()}); "
            "control.json is kept for diagnosis, no calibration was written"
            + (f" (removed the earlier run's {', '.join(stale)})" if stale else "")
            + "; try fewer iterations ([control] max_iter), "
            + ("another fit (more shifts, or [identify] offgoing = \"load_share\")"
               if all((f.get("stability") or {}).get("mode") == "all" for f in fits) else
               "a fit with [identify] stability = \"all\"")
            + ", or [control] plant_robust = true")
    cal = export_calibration(res, out, max_points=opts.calibration_points)
    files += [*cal, cal.sidecar]
    from .plots import save_figures

    files += save_figures(res, exp, out)  # Figs. 4-5, for the report
    return res, files


def record_setting(res, exp, opts, baseline) -> None:
    """Record on ``res`` what export and evaluate map its profiles with: the calibration
    the commands keep (``baseline``, from :func:`logged_baseline`; ({}, "") for a
    plant-tuned feedforward), the shift's operating point (where evaluate's plant runs)
    and the engine map's row of the reduction ([control] engine_map_throttle_pct, the
    row the optimization's bounds used)."""
    from .plant_eval import operating_point

    res.baseline_commands, res.baseline_source = baseline
    res.operating_point = operating_point(exp)
    res.command_mapping = {"throttle_pct": float(opts.engine_map_throttle_pct)}


#: what ``optimize`` writes besides control.json (the calibration and Figs. 4-5)
EXPORTS = ("calibration.csv", "calibration.dcm", "calibration.json", "fig4_inputs.png",
           "fig5_outputs.png")
#: a logged pressure command this far below 0 bar [bar] is an offset and counts as 0
NEGATIVE_COMMAND_TOL_BAR = 0.5
COMMAND_CHANNELS = ("offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar")


def logged_baseline(exp, path) -> tuple[dict, str]:
    """(commands, source) of the shift's logged calibration - what the exported commands
    keep where the optimized profile replaces nothing (the on-coming fill, the off-going
    pressure) and what ``evaluate`` compares with: the plant's exact commands (metadata)
    or the command channels (pressures, and the torque request where logged) - or
    ({}, "") without them: the plant's nominal calibration."""
    from shiftlab.plant import Commands

    if "commands" in exp.metadata:
        try:
            c, what = Commands.from_experiment(exp), "plant metadata"
        except DataError as e:
            raise DataError(f"{path}: its sidecar's `commands` are unusable ({e}); fix or "
                            "remove them") from None
    else:
        have = [ch for ch in COMMAND_CHANNELS if ch in exp]
        if not have:
            return {}, ""
        if len(have) == 1:
            missing = next(ch for ch in COMMAND_CHANNELS if ch not in have)
            raise DataError(f"{path}: has `{have[0]}` but no `{missing}`; the logged "
                            "calibration needs both pressure commands: map the other one, "
                            "or drop this one (the plant's nominal is then the baseline)")
        p = {}
        for ch in COMMAND_CHANNELS:
            a = np.asarray(exp[ch], float)
            low = int(np.argmin(a))
            if a[low] < -NEGATIVE_COMMAND_TOL_BAR:
                raise DataError(f"{path}: `{ch}` is {a[low]:.4g} bar at row {low}; a "
                                "pressure command is >= 0: fix the channel's offset or sign")
            p[ch] = np.maximum(a, 0.0)  # a small offset below 0 commands no pressure
        req = exp["engine_torque_request_Nm"] if "engine_torque_request_Nm" in exp else None
        after = exp.time_from_command >= 0.0  # (before the command it is not replayed)
        if req is not None and not np.all(np.isfinite(req[after])):  # (NaN: "the map")
            bad = int(np.flatnonzero(after)[np.argmax(~np.isfinite(req[after]))])
            raise DataError(f"{path}: `engine_torque_request_Nm` is not finite at row {bad}; "
                            "fill the dropout or drop the channel")
        if req is not None:  # before the command: the driver's map at the plant's own
            # speed, as the optimized commands have it (a logged absolute request there
            # put the two runs at different operating points before the shift)
            req = np.where(exp.time_from_command < 0.0, np.nan, req)
        try:
            c = Commands(exp.time_from_command, p[COMMAND_CHANNELS[0]],
                         p[COMMAND_CHANNELS[1]], req, None)
        except DataError as e:
            raise DataError(f"{path}: its logged commands are unusable ({e}); fix those "
                            "channels or drop them (the plant's nominal calibration is "
                            "then the baseline)") from None
        what = "pressure-command channels"
    return c.to_dict(), f"{path} ({what})"


def evaluate_file(control_path, n_shifts=20, seed=1) -> dict:
    """evaluation dict (see :func:`shiftlab.control.plant_eval.evaluate_result`)."""
    from .plant_eval import evaluate_result

    return evaluate_result(ControlResult.load(control_path), n_shifts, seed)

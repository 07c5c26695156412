"""The quick path shared by ``shiftlab identify`` and ``shiftlab demo``."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from shiftlab.errors import ConfigError
from shiftlab.identify.fit import fit
from shiftlab.identify.optimizers import make_optimizer, resolve_geodesic
from shiftlab.identify.options import IdentifyOptions
from shiftlab.identify.problem import IdentificationProblem
from shiftlab.identify.result import FitResult


def build_model(name: str, model_options: dict | None = None):
    """The model of ``shiftlab identify --model NAME`` (``model_options``: Combined's)."""
    from shiftlab.models import Combined, TorqueConverter

    models = {"torque-converter": TorqueConverter, "combined": Combined}
    if name not in models:
        from shiftlab.errors import suggest

        raise ConfigError(f"unknown model `{name}`{suggest(name, models)}; choose "
                          f"{' or '.join(models)}")
    return Combined(**(model_options or {})) if name == "combined" else models[name]()


#: options added later, at the value that gives the behaviour from before they existed:
#: left out of a checkpoint's fingerprint there, so an older checkpoint resumes (and one
#: of the old behaviour is refused under another value: plain LM steps were geodesic=False)
LATER_OPTIONS = {"offgoing": "capacity", "nuisance_fit": "joint", "geodesic": False}


def problem_from_options(o: IdentifyOptions, experiments, nuisance=None,
                         backend=None) -> IdentificationProblem:
    """The IdentificationProblem that ``shiftlab identify`` fits under options ``o``
    (``nuisance``: the per-shift gain inputs, else ``o.nuisance``)."""
    model = build_model(o.model, o.model_options())
    bounds = {k: tuple(v) for k, v in o.bounds.items()}
    return IdentificationProblem(
        model, experiments, measured=o.measured, scales=o.scales(),
        Q="auto" if o.weighting == "variance" else 1.0, weights=o.weights, R0=o.R0,
        Rbar=o.Rbar, fixed=o.fixed or None, bounds=bounds, estimate_q0=o.estimate_q0,
        substeps=o.substeps, savgol_window=o.savgol_window,
        nuisance=o.nuisance if nuisance is None else list(nuisance),
        nuisance_weight=o.nuisance_weight, nuisance_fit=o.nuisance_fit,
        input_delay_s=o.input_delay_s or None,
        stability=o.stability, stability_weight=o.stability_weight,
        stability_margin=o.stability_margin, torque_path=o.torque_path, backend=backend)


#: a shift file whose record is longer than this [s] is said to be fitted whole (the
#: window import cuts is 1.2 s: 0.3 s before, 0.9 s after the command)
LONG_RECORD_S = 3.0


def _check_paths(paths) -> None:
    for p in paths:
        if not p.exists():
            raise ConfigError(f"{p}: no such file; check the path")
        if p.is_dir():
            raise ConfigError(f"{p}: is a folder; pass its shift files, e.g. {p}/*.csv")


def load_shifts(paths, channel_map=None, rate: float | None = None,
                check_plausibility: bool = True) -> tuple[list, list[str]]:
    """(Experiments named by their file names, what the loader noticed) of shift files,
    one shift per file: a missing file, a folder or a drive log is a ConfigError /
    DataError naming it.  The loader's own warnings (UserWarning) are returned, and
    still raised as warnings for a Python caller."""
    from shiftlab.data import load_shift_file
    from shiftlab.data.load import _as_map
    from shiftlab.data.segment import refuse_drive_log

    channel_map = _as_map(channel_map)  # a ChannelMap, a plain dict, or None
    _check_paths(paths)
    with warnings.catch_warnings(record=True) as caught:  # kept in the result (the CLI
        warnings.simplefilter("always")  # prints the result's warnings, not Python's)
        exps = [load_shift_file(p, channel_map, rate, check_plausibility) for p in paths]
    said = list(dict.fromkeys(str(w.message) for w in caught
                              if w.category is UserWarning))  # (plain: not a library's
    # DeprecationWarning and the like, which are no news about the data)
    for w in caught:  # (a Python caller still sees every one as a warning)
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    for e, p in zip(exps, paths, strict=True):
        e.name = p.name
        refuse_drive_log(e, p)
        tau = e.time_from_command
        if tau[-1] - tau[0] > LONG_RECORD_S:  # fitted whole: steady driving weighs in
            said.append(f"{p}: its record runs {tau[0]:.3g} to {tau[-1]:.3g} s around its "
                        "shift command, and all of it is fitted and scored, steady driving "
                        "as much as the shift; cut the shift's window out of it "
                        "(`shiftlab import --segment`, `--before`/`--after`)")
    seen = {}
    for p in paths:
        if p.name in seen:
            raise ConfigError(f"{seen[p.name]} and {p} share the file name `{p.name}`, "
                              "which keys the fit metrics; rename one of them")
        seen[p.name] = p
    return exps, said


def identify_experiments(train, validate=(), options: IdentifyOptions | None = None,
                         callback=None, theta0=None, checkpoint=None,
                         resume=None, backend=None) -> FitResult:
    """Fit ``options.model`` on Experiments ``train``, validate on ``validate``.

    checkpoint: a :class:`shiftlab.checkpoint.Checkpoint` written after every iteration;
    resume: a state from ``Checkpoint.load()`` to continue from (same inputs/options).
    """
    o = options or IdentifyOptions()
    # "auto" resolved by the number of shifts: result.json records the steps taken
    o = dataclasses.replace(o, geodesic=resolve_geodesic(o.geodesic, len(train)))
    prob = problem_from_options(o, train, backend=backend)
    if o.nuisance_fit == "pre_window" and not prob.nuisance:
        raise ConfigError(
            "`nuisance_fit = \"pre_window\"` calibrates per-shift gains, and this run has "
            f"none ({len(prob.experiments)} training shift(s); nuisance = {o.nuisance!r}): "
            "give two or more training shifts, or drop nuisance_fit")
    from shiftlab.data.validate import check_excitation

    for e, exp in enumerate(prob.experiments):  # a stuck channel: nothing to identify
        check_excitation(prob.y[e], prob.measured, exp.metadata.get("source", exp.name))
    if isinstance(o.profile_ci, list):  # before the fit: a typo must not cost the fit
        from shiftlab.identify.profile import profile_names

        profile_names(prob, o.profile_ci)
    opt = make_optimizer(o.optimizer, geodesic=o.geodesic, max_iter=o.max_iter, gtol=o.gtol,
                         ftol=o.ftol)
    opt.checkpoint, opt.resume = checkpoint, resume
    res = fit(prob, theta0=theta0, optimizer=opt, init=o.init, validate=list(validate),
              callback=callback, covariance=o.covariance,
              options=dataclasses.asdict(o))
    if res.status == "invalid_start":  # never hand back (or save) a result with J = inf
        from shiftlab.errors import SimulationError

        start = "the given θ0" if theta0 is not None else f"the {o.init} start θ"
        raise SimulationError(
            f"{', '.join(prob.names)}: {start} simulates outside the model's valid region, "
            "so nothing was fitted; check the data's units and channel mapping, or set "
            "`init`, `bounds` or `fixed` in [identify]")
    if o.profile_ci:
        from shiftlab.identify.profile import profile_ci

        names = None if o.profile_ci is True else list(o.profile_ci)
        try:
            pc = profile_ci(prob, res, names)
        except ConfigError as e:  # keep the fit; say why there is no profile
            res.warnings.append(f"profile_ci not computed: {e}")
        else:
            res.profile_ci = pc
            res.warnings += [f"profile_ci: {v['message']}" for v in pc.values()
                             if "message" in v][:1]
    return res


def expand_shift_paths(paths) -> list[Path]:
    """Paths, with glob patterns a shell left unexpanded (quoted ``"shifts/*.csv"``)
    expanded by :func:`shiftlab.data.io.expand_paths` (sorted; a pattern that matches
    nothing is named); a folder stays itself (refused by the caller with a hint)."""
    from shiftlab.data.io import expand_paths
    from shiftlab.data.load import SUFFIXES

    return [q for p in paths
            for q in ([Path(p)] if Path(p).is_dir() else expand_paths(str(p), SUFFIXES))]


def identify_files(train, validate=(), out=None, options: IdentifyOptions | None = None,
                   callback=None, force: bool = False, checkpoint: bool = True,
                   resume=None, backend=None, channel_map=None,
                   check_plausibility: bool = True, rate: float | None = None) -> FitResult:
    """Load shift files, fit, validate; write ``out/result.json`` (+ .npz) if ``out``.

    With ``out`` and ``checkpoint``, ``out/checkpoint.{npz,json}`` is written atomically
    after every iteration; ``resume`` (a folder holding one) continues that run - the
    training files and options (except ``max_iter``) must be the same.

    ``fit`` in the result is keyed by file name: {"train": {file: {channel: NRMSE %}}}.
    ``channel_map``: how files that are not in shiftlab's own format name their channels
    and units (a :class:`shiftlab.data.ChannelMap`); ``rate``: resample every file to it
    [Hz] (None: tables at their own rate, MDF logs at 100 Hz); ``check_plausibility=False``
    reads files whose values look implausible - the CLI passes its ``[data]`` section's
    (:meth:`shiftlab.config.DataOptions.loader_args`).
    """
    from shiftlab.data.load import _as_map, loader_fingerprint

    channel_map = _as_map(channel_map)  # a ChannelMap, a plain dict, or None
    train, validate = expand_shift_paths(train), expand_shift_paths(validate)
    if not train:
        raise ConfigError("no training files; pass --train FILE...")
    _check_paths(train + validate)  # every path before any file is read
    tr, loaded = load_shifts(train, channel_map, rate, check_plausibility)
    va, more = load_shifts(validate, channel_map, rate, check_plausibility)
    loaded += [w for w in more if w not in loaded]
    placed = [f"{e.metadata.get('source', '')}: no `command_time_s`" for e in tr + va
              if e.metadata.get("command_time_located")]  # (the fit says those itself)
    loaded = [w for w in loaded if not any(w.startswith(p) for p in placed)]
    ck, state = None, None
    if out is not None and checkpoint or resume is not None:
        from shiftlab.checkpoint import Checkpoint, fingerprint

        o = dataclasses.asdict(options or IdentifyOptions())
        o["geodesic"] = resolve_geodesic(o["geodesic"], len(train))  # the steps taken
        for k, default in LATER_OPTIONS.items():  # at their default: as before the option
            if o[k] == default:  # existed (a checkpoint from then resumes)
                del o[k]
        if "offgoing" not in o:  # the spring is ignored with the capacity input
            del o["return_spring_bar"]
        o.pop("max_iter")  # resuming with a higher limit is fine
        o.pop("profile_ci")  # computed after the fit: does not change it
        o.update(loader_fingerprint(channel_map, rate))  # what the files' bytes mean
        fp = fingerprint("identify", train, o)
        if resume is not None:
            state = Checkpoint(resume, fp).load()
        if out is not None and checkpoint:
            ck = Checkpoint(out, fp).claim()
    res = identify_experiments(tr, va, options, callback, checkpoint=ck, resume=state,
                               backend=backend)
    res.train = [str(p) for p in train]
    res.validate = [str(p) for p in validate]
    res.warnings[:0] = [w for w in loaded if w not in res.warnings]
    res.loader = loader_fingerprint(channel_map, rate)  # what validate reads files with
    if out is not None:
        from shiftlab.cli.common import prepare_out

        prepare_out(Path(out), force, ("result.json",))
        res.save(out)
        from shiftlab.identify.plots import save_figures

        save_figures(res, tr, va, out)  # Fig. 2 / Fig. 3 and convergence, for the report
    return res


def summary_rows(res: FitResult):
    """(split, shift, channel, fit %, rmse, unit) rows for tables."""
    rows = []
    for split in ("train", "validate"):
        for shift, chans in res.metrics.get(split, {}).items():
            for c, m in chans.items():
                rows.append((split, shift, c, m["fit"], m["rmse"], m["unit"]))
    return rows


def _finite(x):
    return x if x is not None and np.isfinite(x) else float("nan")

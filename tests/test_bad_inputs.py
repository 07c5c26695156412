"""Bad inputs get one clear line, never a traceback, never a (partial) result.

Every case builds one broken input (data file, config, fit/control JSON, run folder)
from a good plant shift, then runs it twice:

* through the CLI (``typer`` CliRunner, in process): exit code != 0, exactly one line on
  stderr starting with ``error:``, naming the file / channel / row / key and a fix,
  no ``Traceback``, nothing written into ``--out``;
* through the API (``identify_files``, ``load_config``, ``optimize_files``, ...): a
  :class:`~shiftlab.errors.ShiftlabError` whose message carries the same words.

One subprocess case at the end checks the real console script (stderr, exit code).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from shiftlab.cli import app
from shiftlab.errors import ShiftlabError


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """One canonical plant shift (CSV, 100 Hz) without sidecar."""
    from shiftlab.data import write_experiment
    from shiftlab.plant import ensemble

    d = tmp_path_factory.mktemp("good")
    exp = ensemble(1, seed=0)[0]
    p = write_experiment(exp, d / "shift.csv")
    Path(str(p) + ".json").unlink()
    return p


def _frame(good: Path) -> pd.DataFrame:
    return pd.read_csv(good, float_precision="round_trip")


@dataclass
class Case:
    name: str
    kind: str  # identify | config | optimize | evaluate | report
    build: object  # (tmp, good) -> path of the bad input
    needles: tuple  # every one must appear in the message (case-insensitive)
    extra: list = field(default_factory=list)  # extra CLI args


def csv_case(name, edit, needles, fname="bad.csv"):
    """A CSV built by ``edit(df) -> df | str`` (a str is written verbatim)."""

    def build(tmp, good):
        p = tmp / fname
        r = edit(_frame(good))
        if isinstance(r, str):
            p.write_text(r)
        else:
            r.to_csv(p, index=False, float_format="%.17g")
        return p

    return Case(name, "identify", build, needles)


def _set(col, rows, value):
    def edit(df):
        df[col] = df[col].astype(object) if isinstance(value, str) else df[col].astype(float)
        df.loc[rows, col] = value
        return df
    return edit


def _time_edit(fn):
    def edit(df):
        t = df["time_s"].to_numpy().copy()
        df["time_s"] = fn(t)
        return df
    return edit


def _dup(t):
    t[40] = t[39]
    return t


def _backwards(t):
    t[50], t[51] = t[51], t[50]
    return t


def _gap(t):
    t[60:] += 0.5
    return t


def _mixed(t):
    # first half at 100 Hz, second half at 1 kHz
    k = t.size // 2
    t[k:] = t[k - 1] + 0.001 * np.arange(1, t.size - k + 1)
    return t


def _drop(col):
    return lambda df: df.drop(columns=[col])


def _rename(a, b):
    return lambda df: df.rename(columns={a: b})


def _constant(df):
    for c in df.columns:
        if c != "time_s":
            df[c] = float(df[c].iloc[0])
    return df


def _radps(df):
    for c in ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm"):
        df[c] = df[c] * 2 * np.pi / 60
    return df


def _scaled(factor, *cols):
    """The columns multiplied by ``factor``: logged in another unit than declared."""
    def edit(df):
        for c in cols:
            df[c] = df[c] * factor
        return df
    return edit


def _truncated(fmt):
    def build(tmp, good):
        from shiftlab.data import read_experiment, write_experiment
        from shiftlab.data.mdf import write_mdf

        exp = read_experiment(good)
        if fmt == "parquet":
            p = write_experiment(exp, tmp / "full.parquet")
        else:
            p = write_mdf(exp, tmp / "full.mf4")
        data = Path(p).read_bytes()
        q = tmp / f"bad.{'parquet' if fmt == 'parquet' else 'mf4'}"
        q.write_bytes(data[: len(data) // 2])
        return q

    return Case(f"truncated {fmt}", "identify", build, ("bad.", "truncated|corrupt"))


def toml_case(name, text, needles, kind="config"):
    def build(tmp, good):
        p = tmp / "bad.toml"
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
        return p

    return Case(name, kind, build, needles)


def _fit_json(text):
    def build(tmp, good):
        p = tmp / "result.json"
        p.write_text(text)
        return p
    return build


def _control_json(text):
    def build(tmp, good):
        p = tmp / "control.json"
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
        return p
    return build


def _fit_bytes(data: bytes):
    def build(tmp, good):
        p = tmp / "result.json"
        p.write_bytes(data)
        return p
    return build


def _parquet_timestamps(tmp, good):
    """A Parquet log whose time axis is datetime64 (read as numbers: nanoseconds)."""
    p = tmp / "bad.parquet"
    df = _frame(good)
    df["time_s"] = pd.Timestamp("2026-01-01") + pd.to_timedelta(df["time_s"] + 0.3, unit="s")
    df.to_parquet(p)
    return p


def _fit_variant(tmp, **fields):
    """A combined result.json (nominal θ) with ``fields`` set."""
    from shiftlab.models import Combined

    m = Combined()
    p = tmp / "result.json"
    p.write_text(json.dumps({"model": "combined", "theta": m.theta_to_dict(m.nominal_theta()),
                             **fields}))
    return p


def _run_folder(tmp, files: dict):
    """A run folder holding ``files`` (relative path -> text)."""
    run = tmp / "run"
    for rel, text in files.items():
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_text(text)
    return run


def _sidecar_case(edit, sidecar: dict):
    """The shift (``edit(df)`` of it) with a JSON sidecar holding ``sidecar``."""
    def build(tmp, good):
        p = tmp / "bad.csv"
        df = _frame(good)
        (edit(df) if edit else df).to_csv(p, index=False, float_format="%.17g")
        (tmp / "bad.csv.json").write_text(json.dumps(sidecar))
        return p
    return build


def _duplicate_column(df):
    d = df.assign(_copy=df["engine_speed_rpm"])
    return d.to_csv(index=False).replace("_copy", "engine_speed_rpm", 1)


def _drive_log(df):
    """Three shifts one after the other: a log, not a shift."""
    dt = float(df["time_s"].diff().median())
    span = float(df["time_s"].iloc[-1] - df["time_s"].iloc[0]) + dt
    parts = [df.assign(time_s=df["time_s"] + k * span) for k in range(3)]
    return pd.concat(parts, ignore_index=True)


CASES = [
    csv_case("empty file", lambda df: "", ("bad.csv", "empty")),
    csv_case("a column named twice", _duplicate_column,
             ("bad.csv", "engine_speed_rpm", "twice")),
    csv_case("a drive log, not a shift", _drive_log,
             ("bad.csv", "3 1-2 upshifts", "shiftlab import")),
    csv_case("header only", lambda df: ",".join(df.columns) + "\n", ("bad.csv", "no data rows")),
    csv_case("one sample", lambda df: df.iloc[:1], ("bad.csv", "only 1 sample")),
    csv_case("missing required channel", _drop("turbine_speed_rpm"),
             ("bad.csv", "turbine_speed_rpm", "required")),
    csv_case("misspelled channel", _rename("turbine_speed_rpm", "turbine_sped_rpm"),
             ("bad.csv", "turbine_speed_rpm", "did you mean", "turbine_sped_rpm")),
    csv_case("NaN run", _set("engine_speed_rpm", slice(30, 35), np.nan),
             ("bad.csv", "engine_speed_rpm", "rows 30-35", "nan")),
    csv_case("inf run", _set("engine_torque_Nm", slice(70, 71), np.inf),
             ("bad.csv", "engine_torque_Nm", "rows 70-71", "infinite")),
    csv_case("non-monotonic time", _time_edit(_backwards),
             ("bad.csv", "time_s", "row 51", "sort")),
    csv_case("duplicated timestamp", _time_edit(_dup),
             ("bad.csv", "time_s", "row 40", "repeats", "duplicated")),
    csv_case("gap in time", _time_edit(_gap), ("bad.csv", "time_s", "gap", "row 60")),
    csv_case("mixed sampling rates", _time_edit(_mixed),
             ("bad.csv", "time_s", "sampling", "resample")),
    csv_case("rad/s declared as rpm", _radps, ("bad.csv", "engine_speed_rpm", "rad/s")),
    csv_case("torque in kN*m declared N*m", _scaled(1e-3, "propshaft_torque_Nm"),
             ("bad.csv", "propshaft_torque_Nm", "kN*m", "bad.csv.json")),
    csv_case("pressures in MPa declared bar",
             _scaled(0.1, "offgoing_pressure_bar", "oncoming_pressure_bar"),
             ("bad.csv", "offgoing_pressure_bar", "too low", "MPa")),
    csv_case("turbine speed zero", _set("turbine_speed_rpm", slice(None), 0.0),
             ("bad.csv", "turbine_speed_rpm", "zero", "sensor")),
    csv_case("turbine speed near zero", _set("turbine_speed_rpm", slice(None), 3.0),
             ("bad.csv", "turbine_speed_rpm", "zero", "sensor")),
    csv_case("negative pressure", _set("oncoming_pressure_bar", slice(20, 25), -3.0),
             ("bad.csv", "oncoming_pressure_bar", "row 20", "negative")),
    csv_case("constant signals", _constant, ("bad.csv", "constant", "nothing to identify")),
    csv_case("text in a numeric column", _set("propshaft_torque_Nm", 17, "12,5"),
             ("bad.csv", "propshaft_torque_Nm", "row 17", "'12,5'", "number")),
    csv_case("gigantic value", _set("engine_speed_rpm", 44, 1e300),
             ("bad.csv", "engine_speed_rpm", "unit")),
    csv_case("gigantic torque", _set("engine_torque_Nm", 44, 3e12),
             ("bad.csv", "engine_torque_Nm", "unit")),
    csv_case("time in ms", _time_edit(lambda t: t * 1000), ("bad.csv", "time_s", "ms")),
    csv_case("not a shift file suffix", lambda df: df, ("bad.txt", "unsupported"),
             fname="bad.txt"),
    _truncated("parquet"),
    _truncated("mdf4"),
    toml_case("config sample rate too low", "[data]\nrate_hz = 7\n",
              ("bad.toml", "rate_hz", "[20, 10000] Hz")),
    toml_case("config unknown key", "[identify]\nmax_iters = 5\n",
              ("bad.toml", "[identify]", "max_iters", "did you mean", "max_iter")),
    toml_case("config unknown section", "[identfy]\nmax_iter = 5\n",
              ("bad.toml", "identfy", "identify")),
    toml_case("config wrong type", "[identify]\nmax_iter = \"ten\"\n",
              ("bad.toml", "max_iter", "int", "'ten'")),
    toml_case("config out-of-range control weight", "[control]\nQ = [1.0, -0.3, 3.0, 0, 0]\n",
              ("bad.toml", "[control]", "Q", "non-negative")),
    toml_case("config negative identify weight",
              "[identify]\nweights = { engine_speed = -1.0 }\n",
              ("bad.toml", "weights.engine_speed", ">= 0")),
    toml_case("config invalid TOML", "[identify\nmax_iter = 5\n", ("bad.toml", "invalid toml")),
    toml_case("config channel map to a misspelled channel",
              "[data]\nchannel_map = { EngSpeed = \"engine_sped_rpm\" }\n",
              ("bad.toml", "[data]", "channel_map", "engine_sped_rpm", "engine_speed_rpm")),
    toml_case("config channel map entry of the wrong shape",
              "[data]\nchannel_map = { EngSpeed = [\"engine_speed_rpm\"] }\n",
              ("bad.toml", "[data]", "channel_map", "EngSpeed", "[canonical, unit]")),
    toml_case("config channel map table with a misspelled key",
              "[data]\nchannel_map = { EngSpeed = { chanel = \"engine_speed_rpm\" } }\n",
              ("bad.toml", "channel_map", "EngSpeed", "chanel", "did you mean `channel`")),
    toml_case("config unknown unit", "[data]\nchannel_map = { EngSpeed = \"engine_speed_rpm\" }\n"
              "units = { EngSpeed = \"furlongs\" }\n",
              ("bad.toml", "furlongs", "`units`", "known: rpm")),
    toml_case("config unknown optimizer", "[identify]\noptimizer = \"newton\"\n",
              ("bad.toml", "optimizer", "gauss-newton")),
    toml_case("unknown parameter (fixed)", "[identify]\nfixed = [\"theta99\"]\n",
              ("theta99", "theta"), kind="identify-config"),
    toml_case("unknown parameter (bounds)", "[identify]\nbounds = { thetaa1 = [0, 1] }\n",
              ("thetaa1", "theta1"), kind="identify-config"),
    toml_case("weight for an unknown channel", "[identify]\nweights = { engine_sped = 2.0 }\n",
              ("engine_sped", "engine_speed"), kind="identify-config"),
    Case("train file does not exist", "identify", lambda tmp, good: tmp / "shift_999.csv",
         ("shift_999.csv", "no such file", "check the path")),
    Case("--out is an existing file", "identify-outfile", lambda tmp, good: good,
         ("out.txt", "not a folder", "--out")),
    Case("unknown model", "identify-model", lambda tmp, good: good,
         ("torque-convertr", "torque-converter")),
    Case("fit result missing", "optimize", lambda tmp, good: tmp / "nope" / "result.json",
         ("result.json", "not found")),
    Case("fit result truncated JSON", "optimize", _fit_json('{"theta": [1, 2'),
         ("result.json", "not valid json")),
    Case("fit result of the wrong model", "optimize",
         _fit_json(json.dumps({"model": "torque-converter", "theta": [1.0] * 18})),
         ("result.json", "torque-converter", "combined")),
    Case("control result truncated", "evaluate", _control_json('{"time": [0, 0.1'),
         ("control.json", "not valid json")),
    Case("control result missing key", "evaluate", _control_json('{"time": [0, 0.1]}'),
         ("control", "missing key")),
    Case("fit result not UTF-8 (a UTF-16 export)", "optimize",
         _fit_bytes('{"model": "combined"}'.encode("utf-16")), ("result.json", "utf-8")),
    Case("control result not UTF-8 (a UTF-16 export)", "evaluate",
         _control_json('{"time": [0, 0.1]}'.encode("utf-16")), ("control.json", "utf-8")),
    Case("optimize on a shift with a NaN run", "optimize-shift",
         csv_case("", _set("oncoming_pressure_bar", slice(10, 12), np.nan), ()).build,
         ("bad.csv", "oncoming_pressure_bar", "rows 10-12")),
    Case("identify --resume without a checkpoint", "identify-resume",
         lambda tmp, good: tmp, ("no checkpoint.json", "--resume")),
    Case("optimize --resume without a checkpoint", "optimize-resume",
         lambda tmp, good: tmp, ("no checkpoint.json", "--resume")),
    Case("report of a missing run folder", "report", lambda tmp, good: tmp / "no-such-run",
         ("no-such-run", "--out")),
    # found by a review (2026-12-17): each of these used to run on, or fail inside
    toml_case("misspelled section (identify ran on the defaults)", "[identfy]\nmax_iter = 1\n",
              ("bad.toml", "unknown section", "did you mean `identify`"),
              kind="identify-config"),
    toml_case("input delay longer than a shift", "[identify]\ninput_delay_s = 5.0\n",
              ("bad.toml", "input_delay_s", "0.2")),
    toml_case("a normalization scale of 0", "[identify]\nspeed_rpm = 0.0\n",
              ("bad.toml", "speed_rpm", "positive")),
    toml_case("a parameter the config's model does not have",
              "[identify]\nfixed = [\"theta30\"]\n",
              ("bad.toml", "theta30", "torque-converter", "theta18")),
    toml_case("pre-window gains without the rule start",
              "[identify]\nnuisance_fit = \"pre_window\"\nestimate_q0 = \"all\"\n",
              ("bad.toml", "pre_window", "rule")),
    toml_case("bounds the wrong way round", "[identify]\nbounds = { theta1 = [2.0, 1.0] }\n",
              ("bad.toml", "bounds.theta1", "below")),
    toml_case("a negative reference torque", "[data]\nreference_torque_Nm = -5.0\n",
              ("bad.toml", "reference_torque_Nm", "positive")),
    toml_case("a window before its shift", "[data]\nbefore_s = nan\n",
              ("bad.toml", "before_s", "finite")),
    toml_case("an optimized window ending before the command",
              "[control]\nwindow_end_s = -1.0\n",
              ("bad.toml", "window_end_s", "after the shift command")),
    toml_case("a negative evaluation seed", "[evaluate]\nseed = -1\n",
              ("bad.toml", "seed", ">= 0")),
    toml_case("config that is not UTF-8", b"\xff", ("bad.toml", "UTF-8")),
    Case("fit result with θ entries missing (taken from the nominal θ)", "optimize",
         _fit_json(json.dumps({"model": "combined", "theta": {"theta1": 1.0}})),
         ("result.json", "lacks", "theta2", "37 of the 38")),
    Case("fit result with a model option the model does not have", "optimize",
         lambda tmp, good: _fit_variant(tmp, model_options={"offgoing": "bogus"}),
         ("result.json", "model_options", "offgoing")),
    Case("fit result with an unknown scale", "optimize",
         lambda tmp, good: _fit_variant(tmp, scales={"bogus": 1.0}),
         ("result.json", "unknown scale", "bogus")),
    csv_case("time in s declared as ms", _time_edit(lambda t: t / 1000.0),
             ("bad.csv", "time_s", "unit")),
    csv_case("propshaft speed 9.5x the turbine's (a unit slip)",
             _scaled(60 / (2 * np.pi), "propshaft_speed_rpm"),
             ("bad.csv", "propshaft_speed_rpm", "unit")),
    Case("a record cut before its shift command", "identify", _sidecar_case(
        lambda df: df[df["time_s"] < 0], {"metadata": {"shift_command_time_s": 0.0}}),
        ("bad.csv", "before its shift command", "holds no shift")),
    csv_case("a header unit shiftlab does not know", _rename("engine_speed_rpm",
                                                              "EngSpeed [rpmm]"),
             ("bad.csv", "EngSpeed [rpmm]", "`rpmm`", "did you mean `rpm`",
              "[data.channel_map]")),
    Case("Parquet time stamps instead of seconds", "identify", _parquet_timestamps,
         ("bad.parquet", "time_s", "timestamps", "total_seconds")),
    Case("sidecar units as a list", "identify", _sidecar_case(None, {"units": ["rpm"]}),
         ("bad.csv.json", "`units`", "object")),
    Case("report of a result.json that is not an object", "report",
         lambda tmp, good: _run_folder(tmp, {"result.json": "[]"}),
         ("result.json", "not the result.json", "rerun")),
    Case("report of an evaluation.json of the wrong shape", "report",
         lambda tmp, good: _run_folder(tmp, {"evaluate/evaluation.json": '{"baseline": 3}'}),
         ("evaluation.json", "not the evaluation.json")),
    Case("report.html is a folder", "report",
         lambda tmp, good: _run_folder(tmp, {"report.html/x": "", "result.json": json.dumps(
             {"model": "combined", "status": "converged", "cost": 0.1, "iterations": 1,
              "theta": {"theta1": 1.0}})}),
         ("report.html", "is a folder")),
    Case("control result with its time reversed", "evaluate", _control_json(json.dumps({
        "time": [0.2, 0.1, 0.0], "cost_initial": 1, "cost_final": 1, "status": "converged",
        "profiles": {k: [0, 0, 0] for k in ("engine_torque", "oncoming_clutch",
                                             "offgoing_clutch")}})),
         ("control.json", "`time`", "increasing")),
    Case("control result with a profile short of its time", "evaluate", _control_json(
        json.dumps({"time": [0.0, 0.1, 0.2], "cost_initial": 1, "cost_final": 1,
                    "status": "converged", "profiles": {
                        "engine_torque": [0, 0], "oncoming_clutch": [0, 0, 0],
                        "offgoing_clutch": ["x", 0, 0]}})),
         ("control.json", "profile", "engine_torque|offgoing_clutch")),
]


def _combined_fit(folder: Path) -> Path:
    """A valid combined result.json (nominal θ) next to (not in) the inputs folder."""
    from shiftlab.models import Combined

    p = folder / "fit.json"
    if not p.exists():
        m = Combined()
        p.write_text(json.dumps({"model": "combined",
                                 "theta": m.theta_to_dict(m.nominal_theta())}))
    return p


def _outfile(out: Path) -> Path:
    """An existing plain file where --out should be a folder (inside ``out``)."""
    out.mkdir(exist_ok=True)
    f = out / "out.txt"
    f.write_text("keep me\n")
    return f


def _cli_args(case: Case, bad: Path, out: Path, good: Path) -> list[str]:
    k = case.kind
    if k == "identify":
        return ["identify", "--model", "torque-converter", "--train", str(bad), "--out",
                str(out), "--max-iter", "1"]
    if k == "identify-config":
        return ["identify", "--train", str(good), "--config", str(bad), "--out", str(out),
                "--max-iter", "1"]
    if k == "identify-outfile":
        return ["identify", "--train", str(good), "--out", str(_outfile(out))]
    if k == "identify-model":
        return ["identify", "--model", "torque-convertr", "--train", str(good), "--out",
                str(out)]
    if k == "identify-resume":
        return ["identify", "--train", str(good), "--resume", str(bad)]
    if k in ("optimize-shift", "optimize-resume"):
        fit = _combined_fit(bad.parent.parent if k == "optimize-shift" else bad.parent)
        if k == "optimize-shift":
            return ["optimize", "--fit", str(fit), "--shift", str(bad), "--out", str(out)]
        return ["optimize", "--fit", str(fit), "--shift", str(good), "--resume", str(bad)]
    if k == "config":
        return ["config", "--check", str(bad)]
    if k == "optimize":
        return ["optimize", "--fit", str(bad), "--shift", str(good), "--out", str(out)]
    if k == "evaluate":
        return ["evaluate", "--control", str(bad), "--out", str(out), "--shifts", "1"]
    if k == "report":
        return ["report", str(bad)]
    raise AssertionError(k)


def _api(case: Case, bad: Path, out: Path, good: Path):
    from shiftlab.config import load_config, load_section
    from shiftlab.identify.api import identify_files
    from shiftlab.identify.options import IdentifyOptions

    k = case.kind
    if k == "identify":
        return identify_files([bad], out=out, options=IdentifyOptions(max_iter=1))
    if k == "identify-config":
        opts = load_section(bad, "identify", IdentifyOptions)
        opts.max_iter = 1
        return identify_files([good], out=out, options=opts)
    if k == "identify-model":
        return identify_files([good], out=out,
                              options=IdentifyOptions(model="torque-convertr"))
    if k == "identify-outfile":
        from shiftlab.cli.common import prepare_out

        return prepare_out(_outfile(out), False, ("result.json",))
    if k == "identify-resume":
        return identify_files([good], out=out, resume=bad)
    if k == "optimize-shift":
        from shiftlab.control.api import optimize_files

        return optimize_files(_combined_fit(bad.parent.parent), bad, out)
    if k == "optimize-resume":
        from shiftlab.control.api import optimize_files

        return optimize_files(_combined_fit(bad.parent), good, out, resume=bad)
    if k == "config":
        return load_config(bad)
    if k == "optimize":
        from shiftlab.control.api import optimize_files

        return optimize_files(bad, good, out)
    if k == "evaluate":
        from shiftlab.control.api import evaluate_file

        return evaluate_file(bad, 1, 0)
    if k == "report":
        from shiftlab.report.html import write_report

        return write_report(bad)
    raise AssertionError(k)


def _has(msg: str, needle: str) -> bool:
    m = msg.lower()
    return any(n.lower() in m for n in needle.split("|"))


def _digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_cli_and_api(case, good, tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    bad = case.build(inputs, good)
    before = _digest(inputs)
    good_hash = hashlib.sha256(good.read_bytes()).hexdigest()
    out = tmp_path / "out"

    r = CliRunner().invoke(app, _cli_args(case, bad, out, good) + case.extra)
    err = r.stderr
    assert r.exit_code not in (0, None), f"exit 0 on {case.name}: {r.stdout!r}"
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "Traceback" not in err + r.stdout
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"{case.name}: stderr has {len(lines)} lines: {err!r}"
    line = lines[0]
    assert line.startswith("error:"), line
    assert "internal error" not in line, line
    for n in case.needles:
        assert _has(line, n), f"{case.name}: {n!r} not in {line!r}"
    # nothing written into --out (the folder may exist, empty)
    if out.exists():
        made = [p for p in out.iterdir() if p.name != "out.txt"]
        assert not made, f"{case.name}: wrote {made}"

    with pytest.raises(ShiftlabError) as ei:
        _api(case, bad, out, good)
    msg = str(ei.value)
    for n in case.needles:
        assert _has(msg, n), f"{case.name} (API): {n!r} not in {msg!r}"
    if out.exists():
        assert [p.name for p in out.iterdir() if p.name != "out.txt"] == []
    if case.kind == "identify-outfile":
        assert (out / "out.txt").read_text() == "keep me\n"
    # inputs are never modified
    assert _digest(inputs) == before
    assert hashlib.sha256(good.read_bytes()).hexdigest() == good_hash


def test_case_count():
    assert len(CASES) >= 25


def test_console_script_one_line(good, tmp_path):
    """The installed entry point: real stderr, exit 1, no traceback, nothing written."""
    bad = tmp_path / "bad.csv"
    df = _frame(good)
    df["turbine_sped_rpm"] = df.pop("turbine_speed_rpm")
    df.to_csv(bad, index=False)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-c", "from shiftlab.cli import main; main()",
                        "identify", "--model", "torque-converter", "--train", str(bad),
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), p.stderr
    assert "bad.csv" in lines[0] and "did you mean `turbine_sped_rpm`" in lines[0], lines[0]
    assert "Traceback" not in p.stderr
    assert not out.exists() or not any(out.iterdir())

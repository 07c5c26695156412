"""End to end through the CLI on small data: plant -> import -> identify -> optimize ->
evaluate -> report, plus config; every command's --json output parses."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from shiftlab.cli import app, expand_multi_value


def run(*args, ok=True):
    res = CliRunner().invoke(app, expand_multi_value([str(a) for a in args]))
    if ok:
        assert res.exit_code == 0, res.output
    return res


def test_expand_multi_value():
    assert expand_multi_value(["identify", "--train", "a", "b", "--out", "o"]) == [
        "identify", "--train", "a", "--train", "b", "--out", "o"]


def test_help_texts_are_paragraphs_not_source_lines():
    """A command's docstring is its help: one summary line in the command list, and its
    paragraphs re-wrapped to the terminal, not broken where the source lines end."""
    from shiftlab.cli import paragraphs

    assert paragraphs("""One line.

        A paragraph
        over two lines.""") == "One line.\n\nA paragraph over two lines."
    listed = run("--help", ok=True).output
    assert "Optimize the feedforward controls on an identified model" in listed
    assert "mean cost over several" not in listed  # details stay in `optimize --help`
    detail = " ".join(run("optimize", "--help").output.split())
    assert "with `[control] plant_robust = true` it then tunes" in detail


def test_demo_names_the_metrics_that_got_worse():
    """The demo's summary printed dip, jerk and shift time only; an overshoot 44 % up and
    a flare in 5 % of the shifts went unsaid."""
    from shiftlab.cli.demo_cmd import worse_text

    base = {"torque_dip_Nm": 175.6, "overshoot_Nm": 26.5, "shift_time_s": 0.647,
            "flare": 0.0, "tie_up": 0.55}
    new = {"torque_dip_Nm": 31.2, "overshoot_Nm": 38.2, "shift_time_s": 0.66,
           "flare": 0.05, "tie_up": 0.5}
    assert worse_text(base, new) == ["overshoot_Nm 26.5 -> 38.2 (+44 %)",
                                        "flare in 0 -> 5 % of shifts"]


@pytest.mark.slow
def test_whole_pipeline_through_the_cli(tmp_path):
    data = tmp_path / "data"
    r = run("plant", "--shifts", 3, "--seed", 4, "--out", data, "--json")
    files = json.loads(r.stdout)["files"]
    assert len(files) == 3

    # a vendor-style MDF4 log of these shifts, imported and segmented
    from shiftlab.data import read_experiment, write_mdf

    e = read_experiment(files[0])
    sig = {"EngSpeed": (e.time, e["engine_speed_rpm"], "rpm"),
           "TransInputShaftSpeed": (e.time, e["turbine_speed_rpm"] * 0.10471975511965977,
                                    "rad/s"),
           "OutputShaftSpeed": (e.time, e["propshaft_speed_rpm"], "rpm"),
           "PropShaftTorque": (e.time, e["propshaft_torque_Nm"], "Nm"),
           "EngTorque": (e.time, e["engine_torque_Nm"], "Nm"),
           "ClutchPressure_Offgoing": (e.time, e["offgoing_pressure_bar"] * 100, "kPa"),
           "ClutchPressure_Oncoming": (e.time, e["oncoming_pressure_bar"] * 100, "kPa")}
    log = write_mdf(sig, tmp_path / "log.mf4")
    r = run("import", log, "--out", tmp_path / "imported", "--json")
    assert json.loads(r.stdout)["shifts"] == 1
    imp = read_experiment(json.loads(r.stdout)["files"][0])
    assert abs(imp["turbine_speed_rpm"][5] - e["turbine_speed_rpm"][5]) < 1.0  # rad/s -> rpm

    fit = tmp_path / "fit"
    r = run("identify", "--model", "combined", "--train", files[0], "--validate", files[1],
            "--out", fit, "--max-iter", 3, "--json")
    res = json.loads((fit / "result.json").read_text())
    for key in ("model", "theta", "fit", "cost", "iterations", "status", "scales"):
        assert key in res
    assert len(res["theta"]) == 38 and set(res["fit"]) >= {"train", "validate"}
    assert (fit / "fig3_identification.png").stat().st_size > 10_000  # figures to show
    assert (fit / "convergence.png").is_file()
    r = run("validate", "--fit", fit, "--validate", files[1], "--out", tmp_path / "val",
            "--json")  # the fit on a shift validated later: the score identify gave it
    v = json.loads(r.stdout)
    name = Path(files[1]).name
    assert v["validate"][name] == pytest.approx(res["fit"]["validate"][name], abs=1e-9)
    assert (tmp_path / "val" / "validation.json").is_file()

    cfg = tmp_path / "run.toml"
    cfg.write_text("[control]\nmax_iter = 3\n")
    ctrl = tmp_path / "ctrl"
    run("optimize", "--fit", fit / "result.json", "--shift", files[0], "--out", ctrl,
        "--config", cfg, "--json")
    c = json.loads((ctrl / "control.json").read_text())
    for key in ("cost_initial", "cost_final", "iterations", "status", "profiles"):
        assert key in c

    ev = tmp_path / "eval"
    r = run("evaluate", "--control", ctrl / "control.json", "--shifts", 2, "--seed", 1,
            "--out", ev, "--json")
    e = json.loads((ev / "evaluation.json").read_text())
    s = json.loads(r.stdout)  # every metric more than 5 % worse is named
    assert s["worse"] == [k for k, v in s["metrics"].items()
                          if v["change_pct"] is not None and v["change_pct"] > 5.0]
    assert len(e["baseline"]["per_shift"]) == 2
    for m in ("torque_dip_Nm", "peak_jerk_m_s3", "rms_jerk_m_s3", "vdv_m_s175",
              "shift_time_s", "clutch_energy_J"):
        assert m in e["baseline"]["mean"] and m in e["optimized"]["mean"]
    # --config's [evaluate] sets what the flags leave unset (it was not read at all)
    ecfg = tmp_path / "ev.toml"
    ecfg.write_text("[evaluate]\nshifts = 1\nseed = 4\n")
    run("evaluate", "--control", ctrl, "--config", ecfg, "--out", tmp_path / "ev2")
    e2 = json.loads((tmp_path / "ev2" / "evaluation.json").read_text())
    assert (e2["shifts"], e2["seed"]) == (1, 4)
    run("evaluate", "--control", ctrl, "--config", ecfg, "--seed", 2, "--out", tmp_path / "ev3")
    assert json.loads((tmp_path / "ev3" / "evaluation.json").read_text())["seed"] == 2

    assert (ctrl / "fig4_inputs.png").is_file() and (ctrl / "fig5_outputs.png").is_file()
    r = run("report", tmp_path, "--json")
    html = (tmp_path / "report.html").read_text()
    assert "Identification" in html and "Evaluation on the plant" in html
    assert html.count("<img") >= 4  # the CLI steps' figures are in the report

    # outputs are not overwritten without --force
    r = run("plant", "--shifts", 1, "--out", data, ok=False)
    assert r.exit_code != 0 and "--force" in r.output and "Traceback" not in r.output


def test_a_failed_command_leaves_no_empty_out_folder(tmp_path):
    """The walkthrough's failed optimize runs left empty --out folders behind; a folder
    that already existed, or holds what the run wrote, stays."""
    new = tmp_path / "a" / "ctrl"
    r = run("optimize", "--fit", tmp_path / "missing.json", "--shift", tmp_path / "x.csv",
            "--out", new, ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert not new.exists() and not new.parent.exists()  # nor the parent it made
    old = tmp_path / "kept"
    old.mkdir()
    run("optimize", "--fit", tmp_path / "missing.json", "--shift", tmp_path / "x.csv",
        "--out", old, ok=False)
    assert old.is_dir()
    r = run("report", tmp_path / "x.csv", ok=False)  # missing: not a run folder
    assert r.exit_code == 1 and "no such run folder" in r.output
    (tmp_path / "x.csv").write_text("time_s\n0\n")  # a file is not a run folder
    r = run("report", tmp_path / "x.csv", ok=False)
    assert "is a file; pass the --out folder" in r.output


def test_config_example_validates_and_bad_config_is_one_line(tmp_path):
    r = run("config", "--example")
    f = tmp_path / "ex.toml"
    f.write_text(r.stdout)
    run("config", "--check", f)
    # the [data] examples are commented out (a demo's config.toml must not map a user's
    # channel by an example); uncommented they are valid
    assert "\n# channel_map = {" in r.stdout and "\nchannel_map" not in r.stdout
    f.write_text(r.stdout.replace("\n# channel_map =", "\nchannel_map =")
                 .replace("\n# units =", "\nunits ="))
    run("config", "--check", f)
    bad = tmp_path / "bad.toml"
    bad.write_text("[identify]\noptimiser = 'cg'\n")
    r = run("config", "--check", bad, ok=False)
    assert r.exit_code == 1
    assert "unknown key `optimiser`" in r.output and "did you mean `optimizer`" in r.output
    assert "Traceback" not in r.output
    unit = tmp_path / "unit.toml"  # a bad unit is named as the `units` entry it is
    unit.write_text('[data]\nunits = { TransInputShaftSpeed = "rads" }\n')
    r = run("config", "--check", unit, ok=False)
    assert '`units`: `TransInputShaftSpeed = "rads"` is not a unit' in r.output
    assert "did you mean `rad/s`" in r.output and "channel_map" not in r.output


@pytest.mark.slow
def test_demo_small_config_end_to_end(tmp_path):
    """`shiftlab demo` on a small configuration: every artefact, warnings as clean lines."""
    cfg = tmp_path / "small.toml"
    cfg.write_text("[demo]\ntrain = 2\nvalidate = 1\n[identify]\nmax_iter = 5\n"
                   "[control]\nmax_iter = 3\nplant_max_evals = 0\n[evaluate]\nshifts = 2\n")
    out = tmp_path / "demo"
    r = run("demo", "--out", out, "--config", cfg)
    for f in ("summary.json", "report.html", "identify_combined/result.json",
              "identify_torque_converter/result.json", "control/control.json",
              "control/calibration.dcm", "evaluate/evaluation.json", "data_ensemble.png"):
        assert (out / f).exists(), f
    s = json.loads((out / "summary.json").read_text())
    assert set(s["evaluation"]) == {"baseline", "optimized"}
    assert "UserWarning" not in r.output  # warnings are printed as `warning: ...` lines
    res = json.loads((out / "identify_combined" / "result.json").read_text())
    assert res["stability"]["mode"] == "all" and len(res["free"]) == 32
    # the demo records what `optimize` and `evaluate` record (it bypassed them: no
    # operating point, map row, seed or shift count in its files)
    ctl = json.loads((out / "control" / "control.json").read_text())
    assert ctl["operating_point"]["throttle_pct"] > 0
    assert ctl["command_mapping"]["throttle_pct"] == 30.0
    ev = json.loads((out / "evaluate" / "evaluation.json").read_text())
    assert ev["shifts"] == 2 and ev["seed"] == 1
    assert "model optimum (Figs. 4-5): J" in r.output


def test_identify_profile_ci_through_the_cli(tmp_path):
    """--profile-ci: result.json's profile_ci per free θ, next to the linearized CI; the
    summary prints both; a fit stopped before its minimum is said so, not given a CI; a
    bad option is one clear line."""
    from shiftlab.data import Experiment, write_experiment
    from shiftlab.data.experiment import REQUIRED_COLUMNS
    from shiftlab.models import TorqueConverter
    from test_identify import model_experiments

    m = TorqueConverter()
    exps, _ = model_experiments(m, m.nominal_theta(), E=3, noise=2e-4, seed=3)
    files = []
    for e in exps:  # the converter's channels; the clutch pressures (unused) at zero
        ch = {c: (e[c] if c in e else 0.0 * e.time) for c in REQUIRED_COLUMNS}
        files.append(write_experiment(Experiment(e.time, ch, name=e.name),
                                      tmp_path / f"{e.name}.csv"))
    cfg = tmp_path / "id.toml"
    cfg.write_text('[identify]\nnuisance = []\nestimate_q0 = "all"\n'
                   'profile_ci = ["theta1", "theta16"]\n')
    out = tmp_path / "fit"
    r = run("identify", "--train", *files, "--out", out, "--max-iter", 100, "--config", cfg)
    assert "profile" in r.output and "linearized" in r.output
    res = json.loads((out / "result.json").read_text())
    assert res["status"] == "converged"
    assert set(res["profile_ci"]) == {"theta1", "theta16"}
    for k, v in res["profile_ci"].items():
        lo, hi = v["ci"]
        assert v["converged"] and lo < res["theta"][k] < hi, v
        assert lo < m.nominal_theta()[m.param_names.index(k)] < hi  # the truth
        assert v["linearized"] == list(res["ci"][k])
        assert len(v["points"]) >= 2
    # stopped after 2 iterations: the profile finds lower costs and says why
    r = run("identify", "--train", *files, "--out", tmp_path / "early", "--max-iter", 2,
            "--profile-ci", "--config", cfg)
    assert "not at a minimum" in r.output
    res = json.loads((tmp_path / "early" / "result.json").read_text())
    assert any("fit to convergence" in v.get("message", "") for v in res["profile_ci"].values())
    cfg.write_text('[identify]\nprofile_ci = "yes"\n')
    r = run("identify", "--train", *files, "--out", tmp_path / "x", "--config", cfg, ok=False)
    assert r.exit_code != 0 and "profile_ci" in r.output and "Traceback" not in r.output
    cfg.write_text('[identify]\nnuisance = []\nprofile_ci = ["theta99"]\n')
    r = run("identify", "--train", *files, "--out", tmp_path / "y", "--config", cfg,
            ok=False)  # refused before the fit, which would be lost otherwise
    assert r.exit_code != 0 and "theta99" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "y" / "checkpoint.json").exists()  # no iteration ran
    cfg.write_text('[identify]\nRbar = 0.1\nprofile_ci = true\n')
    r = run("identify", "--train", *files, "--out", tmp_path / "z", "--config", cfg, ok=False)
    assert r.exit_code != 0 and "Rbar" in r.output and "Traceback" not in r.output


def test_summary_keeps_bracketed_text(tmp_path):
    """Rich reads "[...]" as markup: file names and warnings such as "... in [identify]"
    must reach the terminal whole."""
    from shiftlab.cli.common import console
    from shiftlab.cli.identify_cmd import _print_summary
    from shiftlab.identify import FitResult

    m = {"fit": 90.0, "rmse": 3.0, "unit": "rpm"}
    res = FitResult(model="torque-converter", param_names=["theta1"], theta={"theta1": 1.0},
                    free=["theta1"], state_names=[], measured=["engine_speed"], q0={},
                    cost=1.0, cost_start=2.0, grad_norm=0.0, iterations=1, nfev=1,
                    status="converged", message="", optimizer="gauss-newton", scales={},
                    fit={}, metrics={"train": {"[run 1].csv": {"engine_speed": m}}},
                    warnings=["set `init` in [identify]"])
    with console.capture() as cap:
        _print_summary(res, tmp_path / "[out]")
    text = cap.get()
    for part in ("[run 1].csv", "in [identify]", "[out]"):
        assert part in text, (part, text)


def test_plant_excite_varies_the_calibration(tmp_path):
    """`shiftlab plant --excite S`: shift 0 the baseline, the others their own calibration,
    recorded in each file's metadata; an out-of-range spread is a one-line error."""
    from shiftlab.data import read_experiment

    r = run("plant", "--shifts", 2, "--seed", 3, "--excite", 0.5, "--out", tmp_path / "d",
            "--json")
    out = json.loads(r.stdout)
    assert out["excite"] == 0.5
    a, b = (read_experiment(f) for f in out["files"])
    assert a.metadata["excitation"]["boost"] == 0.0
    assert b.metadata["excitation"]["spread"] == 0.5
    assert a.metadata["commands"] != b.metadata["commands"]
    r = run("plant", "--shifts", 2, "--excite", 2, "--out", tmp_path / "e", ok=False)
    assert r.exit_code != 0 and "--excite must lie in [0, 1]" in r.output
    assert "Traceback" not in r.output

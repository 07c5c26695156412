"""A --config file means the same to every command that reads it: the [data] section
reaches import, identify and optimize alike, and a command-line flag beats the file."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from shiftlab.cli import app, expand_multi_value

RAD_S = 2 * np.pi / 60  # rpm -> rad/s


def run(*args, ok=True):
    res = CliRunner().invoke(app, expand_multi_value([str(a) for a in args]))
    if ok:
        assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def shift(tmp_path_factory):
    """(canonical plant shift at 100 Hz, the same shift as a vendor log: engine speed as
    `EngSpd` in rad/s, no sidecar)."""
    from shiftlab.data import write_experiment
    from shiftlab.plant import ensemble

    d = tmp_path_factory.mktemp("shift")
    exp = ensemble(1, seed=0)[0]
    canonical = write_experiment(exp, d / "shift.csv")
    df = exp.to_frame()
    df["engine_speed_rpm"] *= RAD_S
    vendor = d / "vendor.csv"
    df.rename(columns={"engine_speed_rpm": "EngSpd"}).to_csv(vendor, index=False)
    return canonical, vendor


def _config(tmp_path, text):
    p = tmp_path / "run.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("entry", ['["engine_speed_rpm", "rad/s"]',
                                   '{ channel = "engine_speed_rpm", unit = "rad/s" }'])
def test_channel_map_entry_with_its_unit(entry, shift, tmp_path):
    """The documented [canonical, unit] and { channel, unit } forms work from TOML."""
    from shiftlab.data import read_experiment

    canonical, vendor = shift
    cfg = _config(tmp_path, f"[data]\nchannel_map = {{ EngSpd = {entry} }}\n")
    run("config", "--check", cfg)
    r = run("import", vendor, "--config", cfg, "--out", tmp_path / "imp", "--json")
    got = read_experiment(json.loads(r.stdout)["files"][0])
    want = read_experiment(canonical)
    np.testing.assert_allclose(got["engine_speed_rpm"], want["engine_speed_rpm"], rtol=1e-9)


def test_identify_reads_data_section_as_import_does(shift, tmp_path):
    """[data] rate_hz (and the channel map) reach identify exactly as they reach import:
    the fit runs on the grid the imported file has."""
    from shiftlab.data import read_experiment

    _, vendor = shift
    cfg = _config(tmp_path, "[data]\nrate_hz = 50.0\n"
                            "channel_map = { EngSpd = [\"engine_speed_rpm\", \"rad/s\"] }\n")
    r = run("import", vendor, "--config", cfg, "--out", tmp_path / "imp", "--json")
    imported = read_experiment(json.loads(r.stdout)["files"][0])
    fit = tmp_path / "fit"
    run("identify", "--config", cfg, "--train", vendor, "--max-iter", 1, "--out", fit)
    t = np.load(fit / "result.npz")["t"]
    np.testing.assert_allclose(np.diff(t), 0.02, rtol=1e-9)
    np.testing.assert_allclose(t, imported.time_from_command[:t.size], atol=1e-9)
    # validate reads a later shift as the fit read its own: the fit's rate and channel map
    r = run("validate", "--fit", fit, "--validate", vendor, "--json")  # (EngSpd: rad/s)
    v = json.loads(r.stdout)
    assert any("read at the fit's 50 Hz" in w for w in v["notes"])
    assert any("the fit's channel map" in w for w in v["notes"])
    assert v["fit_status"] == "max_iter" and v["validate"]["vendor.csv"]["engine_speed"] > 0


def test_identify_says_what_the_loader_noticed(shift, tmp_path):
    """A loader warning (here: a grid faster than the log, so its samples in between are
    interpolated) is in identify's warnings (which its summary prints) and result.json's."""
    _, vendor = shift
    cfg = _config(tmp_path, "[data]\nrate_hz = 250.0\n"
                            "channel_map = { EngSpd = [\"engine_speed_rpm\", \"rad/s\"] }\n")
    fit = tmp_path / "fit"
    r = run("identify", "--config", cfg, "--train", vendor, "--max-iter", 1, "--out", fit,
            "--json")
    said = "resampled to 250 Hz, but no measured channel is logged faster than 100 Hz"
    assert any(said in w for w in json.loads(r.stdout)["warnings"])
    assert any(said in w for w in json.loads((fit / "result.json").read_text())["warnings"])


def test_reference_torque_alone_is_applied(tmp_path, shift):
    """`reference_torque_Nm` without a channel map still converts a torque logged in %."""
    import pandas as pd

    from shiftlab.data import read_experiment

    canonical, _ = shift
    df = pd.read_csv(canonical)
    df["engine_torque_Nm"] *= 100 / 400
    log = tmp_path / "pct.csv"
    df.rename(columns={"engine_torque_Nm": "EngTorque [%]"}).to_csv(log, index=False)
    cfg = _config(tmp_path, "[data]\nreference_torque_Nm = 400.0\n")
    r = run("import", log, "--config", cfg, "--out", tmp_path / "imp", "--json")
    got = read_experiment(json.loads(r.stdout)["files"][0])
    want = read_experiment(canonical)
    np.testing.assert_allclose(got["engine_torque_Nm"], want["engine_torque_Nm"], rtol=1e-9)


def test_optimize_reads_data_section(shift, tmp_path):
    """optimize --config maps (and resamples) its --shift file by [data], as identify
    does: a vendor log it could not read before."""
    from shiftlab.models import Combined

    _, vendor = shift
    m = Combined()
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"model": "combined",
                               "theta": m.theta_to_dict(m.nominal_theta())}))
    cfg = _config(tmp_path, "[data]\nrate_hz = 50.0\n"
                            "channel_map = { EngSpd = [\"engine_speed_rpm\", \"rad/s\"] }\n"
                            "[control]\nmax_iter = 1\n")
    out = tmp_path / "ctrl"
    run("optimize", "--fit", fit, "--shift", vendor, "--config", cfg, "--out", out)
    t = np.array(json.loads((out / "control.json").read_text())["time"])
    np.testing.assert_allclose(np.diff(t), 0.02, rtol=1e-9)


@pytest.mark.parametrize("given", [False, True])
def test_identify_model_flag_beats_the_config(given, shift, tmp_path):
    """An explicit --model torque-converter (the value of the options' default) overrides
    the file's `model = "combined"`; with neither, the default model is fitted."""
    canonical, _ = shift
    args = ["identify", "--train", canonical, "--max-iter", 1, "--out", tmp_path / "fit",
            "--json"]
    if given:
        cfg = _config(tmp_path, '[identify]\nmodel = "combined"\n')
        args += ["--model", "torque-converter", "--config", cfg]
    res = json.loads(run(*args).stdout)
    assert res["model"] == "torque-converter" and len(res["theta"]) == 18


def test_import_window_without_segment(shift, tmp_path):
    """--before/--after cut a file's record to that window around its command without
    --segment too (they were ignored there, yet identify's window error advised them)."""
    import pandas as pd

    canonical, _ = shift
    r = run("import", canonical, "--before", 0.1, "--after", 0.5, "--out", tmp_path / "w",
            "--json")
    written = json.loads(r.stdout)["files"][0]
    df = pd.read_csv(written)
    tc = json.loads(Path(written + ".json").read_text())["metadata"].get("command_time_s", 0.0)
    assert df["time_s"].iloc[0] == pytest.approx(tc - 0.1) and len(df) == 61
    r = run("import", canonical, "--before", 2.0, "--out", tmp_path / "w2", "--json")
    assert any("ends inside the window (before the command)" in w
               for w in json.loads(r.stdout)["warnings"])


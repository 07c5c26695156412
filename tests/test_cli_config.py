"""A --config file means the same to every command that reads it: the [data] section
reaches import, identify and optimize alike, and a command-line flag beats the file."""

import json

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

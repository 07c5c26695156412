"""The tutorial's own steps and the example script run as written (a check added to the
reader's data path once broke step 0 of docs/tutorial.md, unnoticed)."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from shiftlab.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location(
        "mdf_to_calibration", ROOT / "examples" / "mdf_to_calibration.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tutorial_toml() -> str:
    """The run.toml of docs/tutorial.md §1, as printed there."""
    text = (ROOT / "docs" / "tutorial.md").read_text()
    return re.search(r"```toml\n(\[data\].*?)```", text, re.S).group(1)


def test_tutorial_log_imports_into_one_file_per_shift(tmp_path):
    """§0-§2: the example's log (records around each shift, logging pauses between)
    through `shiftlab import` with the tutorial's run.toml: three shift files, each
    window inside its record, the split said."""
    log = _example().make_log(tmp_path / "drive_log.mf4")
    cfg = tmp_path / "run.toml"
    cfg.write_text(_tutorial_toml())
    r = CliRunner().invoke(app, ["import", str(log), "--config", str(cfg), "--out",
                                 str(tmp_path / "shifts"), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["shifts"] == 3
    assert [w for w in out["warnings"] if "stretches" not in w] == []  # no cut windows
    for k in range(3):
        side = json.loads((tmp_path / "shifts" / f"drive_log_12_{k:03d}.csv.json").read_text())
        assert side["metadata"]["command_time_s"] == pytest.approx(1.02 + 4 * k, abs=0.011)
        assert not side["metadata"]["window_truncated"]


@pytest.mark.slow
def test_example_script_runs_to_a_calibration(tmp_path, capsys):
    """examples/mdf_to_calibration.py end to end: log, identify, optimize, export."""
    _example().main(tmp_path)
    said = capsys.readouterr().out
    assert "3 logged stretches, 3 1-2 upshifts found" in said
    for f in ("calibration.csv", "calibration.dcm", "calibration.json", "control.json"):
        assert (tmp_path / "control" / f).is_file(), f
    assert (tmp_path / "fit" / "result.json").is_file()

"""The HTML report's tables say what their numbers are, and figures sit with their step."""

from __future__ import annotations

import json
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from shiftlab.report.html import write_report  # noqa: E402


def _png(path):
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1])
    fig.savefig(path, dpi=20)
    plt.close(fig)


def _rows(page):
    return {m.group(1): re.findall(r"<td>(.*?)</td>", m.group(0))
            for m in re.finditer(r"<tr><td>([^<]*)</td>.*?</tr>", page)}


def test_report_labels_shares_fixed_parameters_and_places_figures(tmp_path):
    run = tmp_path / "run"
    (run / "fit").mkdir(parents=True)
    (run / "evaluate").mkdir()
    (run / "fit" / "result.json").write_text(json.dumps({
        "model": "combined", "status": "converged", "cost": 0.1, "iterations": 3,
        "theta": {"theta1": 1.0, "theta2": 2.0, "theta3": 3.0},
        "free": ["theta1", "theta2"],
        "ci": {"theta1": [0.5, 1.5], "theta2": [None, None]}}))
    mean_b = {"torque_dip_Nm": 175.6, "flare": 0.0, "tie_up": 0.55}
    mean_o = {"torque_dip_Nm": 31.2, "flare": 0.05, "tie_up": 0.65}
    (run / "evaluate" / "evaluation.json").write_text(json.dumps({
        "baseline": {"mean": mean_b, "per_shift": [{}] * 20},
        "optimized": {"mean": mean_o, "per_shift": [{}] * 20},
        "operating_point": {"throttle_pct": 30.0, "shift_speed_kmh": 30.5}}))
    _png(run / "fit" / "convergence.png")
    _png(run / "fit" / "fig3_identification.png")
    _png(run / "evaluate" / "plant_comparison.png")
    page = write_report(run).read_text()
    rows = _rows(page)
    # yes/no metrics: the mean is a share of shifts, in %, changed in points (not "+18 %")
    assert rows["tie_up"][1].startswith("shifts with a tie-up") and "% of shifts" in rows[
        "tie_up"][1]
    assert rows["tie_up"][2:] == ["55 %", "65 %", "+10 points"]
    assert rows["flare"][2:] == ["0 %", "5 %", "+5 points"]
    assert rows["torque_dip_Nm"][1].endswith("[N·m]") and rows["torque_dip_Nm"][4] == "-82.2 %"
    assert "mean over 20 plant shifts" in page and "30 % throttle" in page
    # a fixed parameter is not an empty CI, an unbounded one is not "None"
    assert rows["theta3"][2:] == ["fixed", "fixed"]
    assert rows["theta2"][2:] == ["unbounded", "unbounded"]
    assert "None" not in page
    # each figure after its step's section, a Fig. before the convergence plot
    order = [page.index(k) for k in ("<h2>Identification", "fit/fig3_identification.png",
                                     "fit/convergence.png", "<h2>Evaluation",
                                     "evaluate/plant_comparison.png")]
    assert order == sorted(order)
    assert "<h2>Figures</h2>" not in page and "Other figures" not in page


def test_report_lists_results_in_the_order_the_run_wrote_them(tmp_path):
    """The demo fits the converter (Fig. 2) before the combined model (Fig. 3), whose
    folder sorts first by name: the report follows the run, not the alphabet."""
    import os

    run = tmp_path / "run"
    for i, name in enumerate(("identify_torque_converter", "identify_combined")):
        (run / name).mkdir(parents=True)
        res = run / name / "result.json"
        res.write_text(json.dumps({"model": name, "status": "converged", "cost": 0.1,
                                   "iterations": 3, "theta": {"theta1": 1.0}}))
        os.utime(res, ns=(10**18 + i * 10**9, 10**18 + i * 10**9))  # written 1 s apart
        _png(run / name / f"fig{2 + i}_identification.png")
    page = write_report(run).read_text()
    order = [page.index(k) for k in ("identify_torque_converter/fig2_identification.png",
                                     "identify_combined/fig3_identification.png")]
    assert order == sorted(order)
    assert page.index("<h3>identify_torque_converter") < page.index("<h3>identify_combined")


def test_report_shows_a_validation_on_later_shifts(tmp_path):
    """`shiftlab validate`'s validation.json gets its own section: fit % per held-out
    shift and channel, the calibrated gains, the warnings."""
    run = tmp_path / "run"
    (run / "val").mkdir(parents=True)
    (run / "val" / "validation.json").write_text(json.dumps({
        "fit": "fit/result.json", "model": "torque-converter",
        "validate": {"s7.csv": {"engine_speed": 81.25, "turbine_speed": 77.5}},
        "gains": {"s7.csv": {"engine_torque": 0.9875}},
        "warnings": ["s7.csv: engine-torque gain calibration: held at 1"]}))
    page = write_report(run).read_text()
    assert "Validation on later shifts" in page and "81.25" in page and "0.9875" in page
    assert "held at 1" in page

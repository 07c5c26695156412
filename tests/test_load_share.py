"""Combined's ``offgoing = "load_share"`` structure and the control's jerk term."""

from __future__ import annotations

import json
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from helpers import LOAD_SHARE, knot_gradient_error
from shiftlab import IdentificationProblem, plant
from shiftlab.control import ControlOptions, ShiftControlProblem
from shiftlab.control.problem import initial_state, internal_torques
from shiftlab.errors import ConfigError, ModelError
from shiftlab.identify import fit
from shiftlab.identify.options import IdentifyOptions
from shiftlab.identify.result import FitResult
from shiftlab.models import Combined, ShiftControl, combined_options


def test_load_share_rule_and_its_options():
    rs = LOAD_SHARE["return_spring"]
    assert rs == pytest.approx(1.0 * 45.0 / 500.0)  # 1 bar through the default scales
    m = Combined(**LOAD_SHARE)
    cap = Combined()
    # locked: it carries the engine torque less the on-coming's share above its spring
    c0, c1 = m.clutch_inputs(0.4, 1.3, 0.2)
    assert float(c0) == pytest.approx(0.4 - (0.2 - rs)) and float(c1) == 0.2
    # released: at most its own capacity above the spring; never negative
    assert float(m.clutch_inputs(0.4, 0.15, 0.2)[0]) == pytest.approx(0.15 - rs)
    assert float(m.clutch_inputs(0.4, 1.3, 0.9)[0]) == 0.0
    assert float(cap.clutch_inputs(0.4, 1.3, 0.2)[0]) == 1.3  # the paper's: as given
    # the rhs acts on the mapped input; the structure keys compilations
    q, th = jnp.asarray([0.45, 0.4, 0.18, 0.5, 0.5, 0.8]), jnp.asarray(m.nominal_theta())
    u = jnp.asarray([0.4, 1.3, 0.2])
    np.testing.assert_allclose(m.rhs(q, th, u), cap.rhs(q, th, jnp.asarray([0.4, 0.4 - 0.2 + rs,
                                                                            0.2])))
    assert m != cap and hash(m) != hash(cap) and m == Combined(**LOAD_SHARE)
    assert Combined(**m.options()) == m
    assert combined_options("capacity") == {"offgoing": "capacity", "return_spring": 0.0}
    with pytest.raises(ModelError, match="offgoing"):
        Combined(offgoing="pressure")
    with pytest.raises(ModelError, match="return_spring"):
        Combined(offgoing="load_share", return_spring=-1.0)
    with pytest.raises(ConfigError, match="combined"):
        IdentifyOptions(model="torque-converter", offgoing="load_share")
    with pytest.raises(ConfigError, match="offgoing"):
        IdentifyOptions(model="combined", offgoing="transmitted")
    with pytest.raises(ConfigError, match="return_spring_bar"):
        IdentifyOptions(model="combined", offgoing="load_share", return_spring_bar=-1)
    assert IdentifyOptions(model="combined", offgoing="load_share").model_options() == LOAD_SHARE


@pytest.fixture(scope="module")
def shift():
    return plant.ensemble(1, seed=0)[0]


@pytest.fixture(scope="module")
def fits(shift):
    """Fig. 3's single-shift fit with both structures (100 Gauss-Newton iterations)."""
    from shiftlab.identify.optimizers import GaussNewton

    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for key, opts in (("capacity", {}), ("load_share", LOAD_SHARE)):
            prob = IdentificationProblem(Combined(**opts), [shift])
            out[key] = fit(prob, optimizer=GaussNewton(max_iter=100), covariance=False)
    return out


def test_load_share_fits_the_propshaft_torque_dip(fits, shift):
    """The torque-phase kink is what the capacity input cannot make (the issue-4
    experiment-3 gap): the propshaft-torque fit gains > 15 points, speeds stay > 90 %."""
    cap = fits["capacity"].fit["train"][shift.name]
    ls = fits["load_share"].fit["train"][shift.name]
    print("\ncapacity", cap, "\nload_share", ls)
    assert ls["propshaft_torque"] >= cap["propshaft_torque"] + 15
    assert min(ls["engine_speed"], ls["turbine_speed"], ls["propshaft_speed"]) >= 90
    assert fits["load_share"].model_options == LOAD_SHARE
    assert fits["capacity"].model_options == combined_options("capacity")


def test_model_options_travel_through_result_json_to_the_control(fits, shift, tmp_path):
    r = fits["load_share"]
    path = r.save(tmp_path / "fit")
    d = json.loads(path.read_text())
    assert d["model_options"] == LOAD_SHARE
    assert FitResult.load(path).model_options == LOAD_SHARE
    prob = ShiftControlProblem(d, shift, ControlOptions(knot_spacing_s=0.05))
    assert prob.model == ShiftControl(**LOAD_SHARE) and prob.model_options == LOAD_SHARE
    # the control's first-sample rule maps the off-going input as the model does
    th = r.theta_vector()
    q0 = initial_state(th, shift, prob.scales, model_options=LOAD_SHARE)
    meas = shift.signals(["propshaft_torque", "engine_torque", "offgoing_clutch",
                          "oncoming_clutch"], prob.scales)[0]
    c0 = Combined(**LOAD_SHARE).clutch_inputs(meas[1], meas[2], meas[3])[0]
    np.testing.assert_allclose(q0[3:5], internal_torques(th, meas[0], meas[1], c0, meas[3]))
    # a shift the fit has no q0 for starts from the rule, through the off-going map
    other = plant.ensemble(1, seed=5)[0]
    p_ls = ShiftControlProblem(d, other, ControlOptions(knot_spacing_s=0.05))
    p_cap = ShiftControlProblem({**d, "model_options": {}}, other,
                                ControlOptions(knot_spacing_s=0.05))
    assert p_ls.q0_source == ["rule"]
    np.testing.assert_allclose(p_ls.q0[0, :6], initial_state(th, other, prob.scales,
                                                             model_options=LOAD_SHARE)[:6])
    assert np.abs(p_ls.q0[0, 3:5] - p_cap.q0[0, 3:5]).max() > 0.05
    # a model object stands for its options too
    from shiftlab.control.problem import model_options

    assert model_options(Combined(**LOAD_SHARE)) == LOAD_SHARE
    assert model_options(ShiftControl(th, **LOAD_SHARE)) == LOAD_SHARE
    # older files (no model_options) are the paper's structure; bad ones are refused
    d.pop("model_options")
    assert ShiftControlProblem(d, shift).model == ShiftControl()
    with pytest.raises(ModelError, match="model_options"):
        ShiftControlProblem({**d, "model_options": {"offgoing": "load_share", "x": 1}}, shift)


def test_jerk_term_gradient_and_breakdown(fits, shift):
    opts = ControlOptions(knot_spacing_s=0.05, jerk_weight=0.05)
    prob = ShiftControlProblem(fits["load_share"], shift, opts)
    assert prob.q0.shape == (1, 8) and prob.q0[0, 7] == prob.q0[0, 5]
    assert prob.model.state_names[-1] == "propshaft_torque_filtered"
    x, J, err = knot_gradient_error(prob, first=3)
    assert err <= 1e-6
    # the jerk row is ½ρ∫((Ῡp − z)/τ)² dt of the simulated trajectory
    plain = ShiftControlProblem(fits["load_share"], shift, ControlOptions(knot_spacing_s=0.05))
    b = prob.cost_breakdown(x)
    assert b["jerk"] > 0 and "jerk" not in plain.cost_breakdown(x)
    assert J == pytest.approx(plain.value(x) + b["jerk"], rel=1e-10)
    with pytest.raises(ConfigError, match="jerk"):
        ControlOptions(jerk_weight=-1.0)
    with pytest.raises(ModelError, match="jerk_tau"):
        ShiftControl(jerk_tau=-0.1)
    # the filter's RK4 step must be stable on the grid (10 ms here)
    with pytest.raises(ConfigError, match="jerk_filter_s"):
        ShiftControlProblem(fits["load_share"], shift, ControlOptions(jerk_weight=0.05,
                                                                      jerk_filter_s=0.004))
    # robust members share one jerk term
    from shiftlab.control.problem import RobustControlProblem

    with pytest.raises(ConfigError, match="jerk"):
        RobustControlProblem([prob, plain])


def test_quick_fit_carries_the_structure(shift):
    from shiftlab.control.fitting import quick_fit

    q = quick_fit([shift], max_iter=5, model_options=LOAD_SHARE)
    assert q.model_options == LOAD_SHARE and q.to_result_json()["model_options"] == LOAD_SHARE
    assert ShiftControlProblem(q, shift).model == ShiftControl(**LOAD_SHARE)


def test_cli_identify_offgoing_and_optimize_with_jerk(tmp_path, shift):
    from shiftlab.data import write_experiment
    from test_cli_e2e import run

    f = write_experiment(shift, tmp_path / "shift.csv")
    out = tmp_path / "fit"
    run("identify", "--model", "combined", "--offgoing", "load_share", "--train", f,
        "--out", out, "--max-iter", 80, "--json")
    res = json.loads((out / "result.json").read_text())
    assert res["model_options"] == LOAD_SHARE
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nmax_iter = 3\njerk_weight = 0.05\n")
    run("optimize", "--fit", out / "result.json", "--shift", f, "--out", tmp_path / "ctrl",
        "--config", cfg, "--json")
    c = json.loads((tmp_path / "ctrl" / "control.json").read_text())
    assert "jerk" in c["breakdown"]["final"] and np.array(c["states"]).shape[1] == 8
    assert c["state_names"][-1] == "propshaft_torque_filtered"
    assert c["model_options"] == LOAD_SHARE
    bad = run("identify", "--model", "torque-converter", "--offgoing", "load_share",
              "--train", f, "--out", tmp_path / "bad", ok=False)
    assert bad.exit_code != 0 and "Traceback" not in bad.output
    assert "offgoing" in bad.output and "combined" in bad.output
    # the option in a config without `model`, the model by flag: one run (docs' workflow)
    idc = tmp_path / "id.toml"
    idc.write_text('[identify]\nnuisance = []\noffgoing = "load_share"\n')
    run("identify", "--model", "combined", "--train", f, "--out", tmp_path / "fit2",
        "--config", idc, "--max-iter", 2, "--json")
    res2 = json.loads((tmp_path / "fit2" / "result.json").read_text())
    assert res2["model_options"]["offgoing"] == "load_share"
    alone = run("identify", "--train", f, "--out", tmp_path / "bad2", "--config", idc, ok=False)
    assert alone.exit_code == 1 and 'set `model = "combined"` (or pass --model combined)' \
        in alone.output


@pytest.mark.parametrize("rs", [0.0, 0.09, 0.24, 0.6])
def test_equation_error_start_maps_every_torque_path_entry(rs):
    """The start writes eq. (4)'s 18 torque-path entries by name, whatever the spring (a
    probe of the regressor structure lost θ25/θ30/θ35 once the map sent it to 0)."""
    from shiftlab.identify.canonical import torque_path_names
    from shiftlab.identify.initial import _torque_path_entries

    m = Combined(offgoing="load_share", return_spring=rs)
    ent = _torque_path_entries(m)
    assert sorted(m.param_names[j] for j in ent) == sorted(torque_path_names())
    assert ent[m.param_index(["theta25"])[0]] == ("B", 0, 1)  # Υp1 row, off-going column
    assert ent[m.param_index(["theta38"])[0]] == ("B", 2, 2)  # Υp row, on-coming column

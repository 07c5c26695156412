"""Figures of the control optimization (return matplotlib Figures; nothing is shown).

* :func:`plot_inputs` — the paper's Fig. 4: optimized inputs vs initial guess vs measurement.
* :func:`plot_outputs` — Fig. 5: model states/outputs vs setpoints (optimized, initial
  guess, measurement).
* :func:`plot_plant_comparison` — before/after on the plant (baseline vs optimized commands).
"""

from __future__ import annotations

import numpy as np


def _fig(n, h=1.9):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(n, 1, figsize=(7.5, h * n), sharex=True)
    return fig, np.atleast_1d(axes)


def plot_inputs(result, measurement=None):
    """Fig. 4: engine torque (state q7), its rate and the on-coming clutch torque [N*m]."""
    T = float(result.scales.get("torque_Nm", 500.0))
    p, t = result.profiles, result.time
    fig, ax = _fig(3)
    rows = [("engine_torque", "engine torque\n[N·m]"),
            ("engine_torque_rate", "engine torque rate\n[N·m/s]"),
            ("oncoming_clutch", "on-coming clutch\ntorque [N·m]")]
    for a, (k, lab) in zip(ax, rows, strict=True):
        if f"measured_{k}" in p:
            a.plot(t, T * p[f"measured_{k}"], ".", ms=3, color="0.4", label="measurement")
        elif k == "engine_torque_rate":
            a.plot(t, T * np.gradient(p["measured_engine_torque"], t), ".", ms=3, color="0.4",
                   label="measurement")
        a.plot(t, T * p[f"initial_{k}"], "-.", color="tab:orange", label="initial guess")
        a.plot(t, T * p[k], "-", color="tab:blue", label="optimized")
        a.set_ylabel(lab)
        a.axvline(0, color="0.8", lw=0.8)
        a.grid(alpha=0.3)
    ax[0].legend(loc="best", fontsize=8)
    ax[-1].set_xlabel("time since shift command [s]")
    fig.align_ylabels(ax)
    fig.suptitle(f"Fig. 4 — control inputs (J {result.cost_initial:.3g} → {result.cost_final:.3g})")
    fig.tight_layout()
    return fig


def plot_outputs(result, measured_outputs=None):
    """Fig. 5: the five outputs of eq. (12) (propshaft torque and engine torque in N*m)."""
    T = float(result.scales.get("torque_Nm", 500.0))
    t = result.time
    names = ["propshaft torque [N·m]", "engine torque [N·m]", "speed ratio Np/Nf [-]",
             "torque ratio Tf/Tp [-]", "efficiency η [-]"]
    scale = [T, T, 1, 1, 1]
    fig, ax = _fig(5, 1.6)
    for j, a in enumerate(ax):
        if measured_outputs is not None:
            a.plot(t, scale[j] * measured_outputs[:, j], ".", ms=3, color="0.4",
                   label="measurement")
        a.plot(t, scale[j] * result.initial_outputs[:, j], "-.", color="tab:orange",
               label="initial guess")
        a.plot(t, scale[j] * result.outputs[:, j], "-", color="tab:blue", label="optimized")
        a.plot(t, scale[j] * result.setpoints[:, j], "--", color="tab:green", label="setpoint")
        a.set_ylabel(names[j], fontsize=8)
        a.grid(alpha=0.3)
    ax[0].legend(loc="best", fontsize=7, ncol=2)
    ax[-1].set_xlabel("time since shift command [s]")
    fig.align_ylabels(ax)
    fig.suptitle("Fig. 5 — model outputs vs setpoints")
    fig.tight_layout()
    return fig


def plot_plant_comparison(baseline, optimized, labels=("baseline", "optimized")):
    """Before/after on the plant: lists of PlantTrajectory (an ensemble each)."""
    fig, ax = _fig(5, 1.8)
    keys = [("propshaft_torque_Nm", "propshaft torque [N·m]"),
            ("engine_speed_rpm", "engine (solid) /\nturbine (dashed) [rpm]"),
            ("engine_torque_Nm", "engine torque [N·m]"),
            ("oncoming_pressure_bar", "on-coming pressure [bar]"),
            ("vehicle_accel_m_s2", "vehicle accel. [m/s²]")]
    for trajs, c, lab in ((baseline, "tab:orange", labels[0]), (optimized, "tab:blue", labels[1])):
        for i, tr in enumerate(trajs):
            kw = dict(color=c, lw=0.8, alpha=0.5, label=lab if i == 0 else None)
            for a, (k, _) in zip(ax, keys, strict=True):
                a.plot(tr.time, tr[k], **kw)
            ax[1].plot(tr.time, tr["turbine_speed_rpm"], color=c, lw=0.6, alpha=0.4, ls="--")
    for a, (_, lab) in zip(ax, keys, strict=True):
        a.set_ylabel(lab, fontsize=8)
        a.grid(alpha=0.3)
    ax[0].legend(loc="best", fontsize=8)
    ax[-1].set_xlabel("time since shift command [s]")
    fig.align_ylabels(ax)
    fig.suptitle("Plant: baseline calibration vs optimized feedforward")
    fig.tight_layout()
    return fig


def save_figures(result, shift, folder) -> list:
    """Write ``fig4_inputs.png`` and ``fig5_outputs.png`` (the paper's Figs. 4-5) of a
    control result into ``folder``; returns their paths (none for a result whose model
    trajectory was invalid; :func:`shiftlab.report.figures.save_figures`)."""
    from shiftlab.report.figures import save_figures as save

    if result.status == "invalid_model_trajectory":
        return []
    return save([("fig4_inputs.png", lambda: plot_inputs(result, shift)),
                 ("fig5_outputs.png", lambda: plot_outputs(result))], folder)

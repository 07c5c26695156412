"""Figures of the truth plant: ``python -m shiftlab.plant._figures [outdir]``.

Writes ``plant_nominal.png`` (one nominal shift, true signals) and ``plant_ensemble.png``
(10 measured ensemble shifts at 100 Hz) into ``outdir`` (default ``docs``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from shiftlab.plant import SensorModel, ensemble, simulate_shift  # noqa: E402


def _phase_lines(ax, ph):
    for key, ls in (("fill_end_s", ":"), ("torque_phase_end_s", "--"), ("sync_s", "-.")):
        if ph.get(key) is not None:
            ax.axvline(ph[key], color="0.5", lw=0.8, ls=ls)


def nominal_figure(path):
    tr = simulate_shift(t_before=0.3, t_after=1.0)
    t, s, ph, p = tr.time, tr.signals, tr.phases, tr.params
    fig, ax = plt.subplots(4, 1, figsize=(9, 10.5), sharex=True)
    a = ax[0]
    a.plot(t, s["engine_speed_rpm"], label="engine")
    a.plot(t, s["turbine_speed_rpm"], label="turbine")
    a.plot(t, p.gear_ratio_1 * s["propshaft_speed_rpm"], "k:", lw=0.8, label="R1 × propshaft")
    a.plot(t, p.gear_ratio_2 * s["propshaft_speed_rpm"], "k--", lw=0.8, label="R2 × propshaft")
    a.plot(t, s["propshaft_speed_rpm"], label="propshaft")
    a.set_ylabel("speed [rpm]")
    a.legend(loc="center left", fontsize=8, ncol=2)
    a.set_title("Truth plant: nominal power-on 1-2 upshift (30 % throttle, "
                f"{p.shift_speed_kmh:g} km/h)")
    a = ax[1]
    a.plot(t, s["propshaft_torque_Nm"], lw=1.6, label="propshaft T_s")
    a.plot(t, s["engine_torque_Nm"], label="engine delivered")
    a.plot(t, s["turbine_torque_Nm"], label="turbine")
    a.plot(t, s["offgoing_clutch_torque_Nm"], label="off-going clutch")
    a.plot(t, s["oncoming_clutch_torque_Nm"], label="on-coming clutch")
    a.set_ylabel("torque [N·m]")
    # left, below the pre-shift propshaft torque: upper right hid its overshoot at sync
    a.legend(loc="upper left", bbox_to_anchor=(0.0, 0.82), fontsize=8, ncol=2)
    a = ax[2]
    a.plot(t, s["offgoing_pressure_bar"], "C0", label="off-going")
    a.plot(t, s["offgoing_pressure_cmd_bar"], "C0:", label="off-going cmd")
    a.plot(t, s["oncoming_pressure_bar"], "C1", label="on-coming")
    a.plot(t, s["oncoming_pressure_cmd_bar"], "C1:", label="on-coming cmd")
    a.set_ylabel("pressure [bar]")
    b = a.twinx()  # a fraction, not a pressure: its own axis
    b.plot(t, s["torque_reduction_cmd"], "C2:", label="torque red. cmd (right)")
    b.set_ylabel("torque reduction cmd [-]", color="C2")
    b.set_ylim(-0.02, 1.0)
    h, lab = a.get_legend_handles_labels()
    h2, lab2 = b.get_legend_handles_labels()
    # before the command, between the two pressure levels: upper right hid the
    # on-coming pressure's ramp to lock-up
    a.legend(h + h2, lab + lab2, loc="center left", fontsize=7, ncol=1)
    a = ax[3]
    a.plot(t, s["vehicle_accel_m_s2"], label="vehicle acceleration")
    a.set_ylabel("vehicle accel. [m/s²]")
    a.set_xlabel("time since shift command [s]  (dotted: fill end, dashed: off-going "
                 "release, dash-dot: sync)")
    for a in ax:
        _phase_lines(a, ph)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def ensemble_figure(path, n=10):
    exps = ensemble(n, seed=0, rate=100, sensors=SensorModel())
    fig, ax = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
    for i, e in enumerate(exps):
        c = f"C{i % 10}"
        ax[0].plot(e.time, e["engine_speed_rpm"], c, lw=0.8)
        ax[0].plot(e.time, e["turbine_speed_rpm"], c, lw=0.8, ls="--")
        ax[1].plot(e.time, e["propshaft_torque_Nm"], c, lw=0.8)
        ax[2].plot(e.time, e["oncoming_pressure_bar"], c, lw=0.8)
        ax[2].plot(e.time, e["offgoing_pressure_bar"], c, lw=0.8, ls="--")
    ax[0].set_ylabel("speed [rpm]\n(solid engine, dashed turbine)")
    ax[1].set_ylabel("propshaft torque [N·m]")
    ax[2].set_ylabel("pressure [bar]\n(solid on-coming, dashed off-going)")
    ax[2].set_xlabel("time since shift command [s]")
    ax[0].set_title(f"Truth plant ensemble: {n} shifts, 100 Hz with sensor noise (seed 0)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(outdir="docs"):
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    nominal_figure(out / "plant_nominal.png")
    ensemble_figure(out / "plant_ensemble.png")
    print(f"wrote {out / 'plant_nominal.png'} and {out / 'plant_ensemble.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:])

"""Figures (each function returns a :class:`matplotlib.figure.Figure`; no pyplot state)."""

from __future__ import annotations

from matplotlib.figure import Figure

from shiftlab.data.experiment import Experiment
from shiftlab.errors import DataError

#: panel title, y label and channel order of the experiment plot (paper's Fig. 2 top)
PANELS = (
    ("speeds", "speed [rpm]",
     ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm")),
    ("torques", "torque [N·m]",
     ("engine_torque_Nm", "engine_torque_request_Nm", "propshaft_torque_Nm")),
    ("pressures", "pressure [bar]",
     ("offgoing_pressure_bar", "oncoming_pressure_bar", "offgoing_pressure_cmd_bar",
      "oncoming_pressure_cmd_bar")),
)
_LINESTYLES = ("-", ":", "--", "-.")


def _panel_of(channel: str) -> int:
    for i, (_, _, chans) in enumerate(PANELS):
        if channel in chans:
            return i
    if channel.endswith("_rpm"):
        return 0
    if channel.endswith("_Nm"):
        return 1
    if channel.endswith("_bar"):
        return 2
    return len(PANELS)  # anything else gets its own "other" panel


def plot_experiment(exp_or_list, channels=None, ax=None, labels=None, styles=None) -> Figure:
    """Channels of one or several experiments on a shared time axis, stacked panels.

    Panels: speeds [rpm], torques [N*m], pressures [bar] (plus "other" for the rest),
    only those with something to show.  ``channels``: subset to plot (default: every
    canonical channel present).  ``ax``: a sequence of Axes, one per panel, to draw into.
    ``labels``: one legend label per experiment (default: names).  ``styles``: one dict
    of line keyword arguments per experiment (default: solid, dotted, dashed, ... for up
    to 4 experiments, named in the legend; all solid for more); colours identify
    channels, line styles experiments.  Time axis: time from the shift command.
    """
    exps = [exp_or_list] if isinstance(exp_or_list, Experiment) else list(exp_or_list)
    if not exps:
        raise DataError("plot_experiment: no experiments given")
    if channels is None:
        order = [c for _, _, cs in PANELS for c in cs]
        channels = [c for c in order if any(c in e for e in exps)]
    else:
        channels = list(channels)
        for c in channels:
            if not any(c in e for e in exps):
                exps[0][c]  # raises DataError naming the channel with a suggestion
    if labels is None:
        labels = [e.name for e in exps]
    if styles is None:  # up to 4 experiments told apart by line style (in the legend);
        # more share one (their legend is per channel, a style would be unexplained)
        styles = [{"linestyle": _LINESTYLES[i % len(_LINESTYLES)] if len(exps) <= 4 else "-"}
                  for i in range(len(exps))]
    if len(labels) != len(exps) or len(styles) != len(exps):
        raise DataError(
            f"plot_experiment: {len(exps)} experiments but {len(labels)} labels and "
            f"{len(styles)} styles; give one per experiment"
        )
    used = sorted({_panel_of(c) for c in channels})
    if ax is None:
        fig = Figure(figsize=(7.0, 2.0 + 1.8 * len(used)), layout="constrained")
        axes = fig.subplots(len(used), 1, sharex=True, squeeze=False)[:, 0]
    else:
        axes = [ax] if hasattr(ax, "plot") else list(ax)
        if len(axes) != len(used):
            raise DataError(
                f"plot_experiment: needs {len(used)} axes (one per panel), got {len(axes)}"
            )
        fig = axes[0].figure
    colors = {c: f"C{i}" for i, c in enumerate(channels)}
    # up to 4 experiments: one legend entry per channel and experiment; more: per channel
    # (an ensemble's legend would otherwise outgrow the figure)
    per_exp = 1 < len(exps) <= 4
    for a, p in zip(axes, used, strict=True):
        for c in [c for c in channels if _panel_of(c) == p]:
            first = True
            for e, lab, sty in zip(exps, labels, styles, strict=True):
                if c not in e:
                    continue
                kw = {"color": colors[c], "linewidth": 1.2 if per_exp or len(exps) == 1
                      else 0.8, **sty}
                label = f"{c} ({lab})" if per_exp else (c if first else "_nolegend_")
                a.plot(e.time_from_command, e[c], label=label, **kw)
                first = False
        a.set_ylabel(PANELS[p][1] if p < len(PANELS) else "value")
        a.grid(True, alpha=0.3)
        a.legend(fontsize="x-small", loc="best")
    axes[-1].set_xlabel("time since shift command [s]")
    if len(exps) > 4:
        axes[0].set_title(f"{len(exps)} experiments ({labels[0]} … {labels[-1]})",
                          fontsize="small")
    return fig


__all__ = ["plot_experiment"]


def save_figures(drawers, folder) -> list:
    """Draw and write figures into ``folder``: ``drawers`` are (file name, function
    returning a Figure) pairs.  A figure that cannot be drawn is skipped with a warning
    (a figure never fails the run that computed its data); returns the written paths."""
    import warnings
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = []
    for name, draw in drawers:
        try:
            fig = draw()
        except Exception as e:  # noqa: BLE001 - say so, do not fail the run
            warnings.warn(f"{name} not written: {e}", stacklevel=3)
            continue
        fig.savefig(Path(folder) / name, dpi=110, bbox_inches="tight")
        plt.close(fig)
        out.append(Path(folder) / name)
    return out

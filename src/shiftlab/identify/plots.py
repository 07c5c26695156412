"""Figures like the paper's Fig. 2 and Fig. 3 (functions return matplotlib Figures)."""

from __future__ import annotations

import numpy as np

from shiftlab.data import Experiment
from shiftlab.identify.metrics import fit_text

_LABEL = {"engine_speed": "engine speed", "turbine_speed": "turbine speed",
          "propshaft_speed": "propshaft speed", "propshaft_torque": "propshaft torque",
          "engine_torque": "engine torque", "offgoing_clutch": "off-going clutch",
          "oncoming_clutch": "on-coming clutch"}


def _fit_label(f) -> str:
    """"NRMSE fit 97.2 %" (or "diverged") for a legend: the % alone does not say what."""
    text = fit_text(f)
    return text if text == "diverged" else f"NRMSE fit {text}"


def _phys(name, x, scales):
    return Experiment.denormalize(name, x, scales)


def fig2(result, train_exp: Experiment, val_exp: Experiment, scales=None, train_index=0):
    """Paper Fig. 2: inputs of one training (grey, dotted) and the validation shift (black,
    solid); model vs measurement for identification (4th panel) and validation (5th
    panel), coloured by channel (engine speed C0, turbine speed C1)."""
    import matplotlib.pyplot as plt

    from shiftlab.data import Scales

    sc = scales or Scales(**result.scales)
    inputs = ["engine_torque", "propshaft_torque", "propshaft_speed"]
    fig, ax = plt.subplots(5, 1, figsize=(7.5, 10), sharex=True, constrained_layout=True)
    for i, n in enumerate(inputs):
        ax[i].plot(train_exp.time_from_command, _phys(n, train_exp.signal(n, sc), sc), ":",
                   color="C7", label=f"training input ({train_exp.name})")
        ax[i].plot(val_exp.time_from_command, _phys(n, val_exp.signal(n, sc), sc), "-",
                   color="k", lw=1.0, label=f"validation input ({val_exp.name})")
        unit = "N·m" if "torque" in n else "rpm"
        ax[i].set_ylabel(f"{_LABEL[n]} [{unit}]")
    ax[0].legend(fontsize=7, loc="best")
    for k, (exp, states, title, split) in enumerate([
            (train_exp, result.train_states[train_index], "identification", "train"),
            (val_exp, result.validate_states[0], "validation", "validate")]):
        a = ax[3 + k]
        tau = exp.time_from_command
        m = min(tau.size, states.shape[0])  # the shift's own grid
        for c, n in enumerate(["engine_speed", "turbine_speed"]):
            si = result.state_names.index(n)
            a.plot(tau, _phys(n, exp.signal(n, sc), sc), ".", ms=2.5,
                   color=f"C{c}", label=f"{_LABEL[n]} measured")
            f = result.fit[split][exp.name][n]
            a.plot(tau[:m], _phys(n, states[:m, si], sc), "-", color=f"C{c}",
                   label=f"model ({_fit_label(f)})")
        a.set_ylabel("speed [rpm]")
        a.set_title(f"{title}: {exp.name}", fontsize=9)
        a.legend(fontsize=7, ncol=2, loc="best")
    ax[-1].set_xlabel("time since shift command [s]")
    fig.suptitle(f"Torque-converter model, {len(result.theta)} parameters, trained on "
                 f"{len(result.train)} shifts\n(shown: {train_exp.name}; validated on "
                 f"{val_exp.name})")
    return fig


def fig3(result, exp: Experiment, scales=None, index=0, split="train", states=None):
    """Paper Fig. 3: measured (dots) vs model (lines) for every measured channel."""
    import matplotlib.pyplot as plt

    from shiftlab.data import Scales

    sc = scales or Scales(**result.scales)
    meas = result.measured
    st = states if states is not None else (
        result.train_states[index] if split == "train" else result.validate_states[index])
    fig, ax = plt.subplots(len(meas), 1, figsize=(7.5, 2.2 * len(meas)), sharex=True,
                           constrained_layout=True)
    ax = np.atleast_1d(ax)
    tau = exp.time_from_command
    k = min(tau.size, st.shape[0])  # the shift's own grid
    for a, n in zip(ax, meas, strict=True):
        si = result.state_names.index(n)
        a.plot(tau, _phys(n, exp.signal(n, sc), sc), ".", ms=2.5, color="C7",
               label="measured")
        f = result.fit.get(split, {}).get(exp.name, {}).get(n)
        lab = "model" + (f" ({_fit_label(f)})" if f is not None else "")
        a.plot(tau[:k], _phys(n, st[:k, si], sc), "-", color="C3", label=lab)
        unit = "N·m" if "torque" in n else "rpm"
        a.set_ylabel(f"{_LABEL[n]} [{unit}]")
        a.legend(fontsize=7, loc="best")
    ax[-1].set_xlabel("time since shift command [s]")
    fig.suptitle(f"{result.model} model{result.structure_label()}, {_count(result)}, "
                 f"{split}: {exp.name}")
    return fig


def _count(result) -> str:
    """"38 parameters (32 free)" ("18 parameters" when all are free)."""
    n_all, n_free = len(result.theta), len(result.free)
    return f"{n_all} parameters" if n_free == n_all else f"{n_all} parameters ({n_free} free)"


def convergence(result):
    """Cost and gradient-norm histories (log scale); the title names the model and the
    number of training shifts, and the optimizer's outcome."""
    import textwrap

    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2), constrained_layout=True)
    ax[0].semilogy(result.cost_history)
    ax[0].set_title("cost J", fontsize=10)
    ax[0].set_ylabel("J (normalized signals) [-]")
    ax[1].semilogy(result.grad_norm_history)
    ax[1].set_title("gradient norm |dJ/dz| (z: scaled θ and q0)", fontsize=10)
    ax[1].set_ylabel("|dJ/dz| [-]")
    for a in ax:
        a.set_xlabel("iteration")
        a.grid(alpha=0.3)
    n_train = len(getattr(result, "train", ()) or ())
    head = (f"{result.model} model{result.structure_label()}, {_count(result)}"
            + (f", {n_train} training shift{'s' if n_train != 1 else ''}" if n_train else ""))
    msg = str(result.message)
    # "converged: converged (...)": the status once
    outcome = msg if msg.split(" ", 1)[0].rstrip(":(").lower() == str(result.status).lower() \
        else f"{result.status}: {msg}"
    fig.suptitle("\n".join([head, *textwrap.wrap(outcome, 120)[:2]]), fontsize=9)
    return fig


def save_figures(result, train, validate, folder) -> list:
    """Write the paper-style figures of a fit into ``folder`` and return their paths:
    ``fig2_identification.png`` (several training shifts and a validation shift: Fig. 2)
    or ``fig3_identification.png`` (model vs measurement on the first training shift:
    Fig. 3), and ``convergence.png`` (:func:`shiftlab.report.figures.save_figures`)."""
    from shiftlab.report.figures import save_figures as save

    train, validate = list(train), list(validate)
    todo = [("convergence.png", lambda: convergence(result))]
    if len(train) > 1 and validate:
        todo.insert(0, ("fig2_identification.png", lambda: fig2(result, train[0], validate[0])))
    elif train:
        todo.insert(0, ("fig3_identification.png", lambda: fig3(result, train[0])))
    return save(todo, folder)

"""Export optimized profiles as a calibration table a controller can take.

Two formats, both on the axis "time since shift command" [s] (τ ≥ 0 only):

**CSV** (``calibration.csv``): columns ``time_since_shift_command_s``,
``engine_torque_Nm`` (the engine torque target, the reduction included: a model optimum's
is control.json's ``engine_torque`` profile times the torque scale, at the shift's own
level and time, no lead; a plant-tuned feedforward's is its request on the reference
plant's engine map at the mapping's driver demand, sent 50 ms early, times one minus its
reduction), ``engine_torque_reduction`` (fraction 0..1 of the map torque at the engine
map's row of ``CommandMapping.throttle_pct``; a model optimum's is sent 25 ms early, a
plant-tuned feedforward's is its own phase command, with no lead; a controller takes
this or the torque target, not both: the target is the same command as a torque, at the
logged shift's level for a model optimum), ``oncoming_pressure_cmd_bar`` (the model's
clutch torque / clutch gain + return spring, sent 32 ms early against the fill lag; the
fill itself kept from the baseline), ``offgoing_pressure_cmd_bar`` (kept from the
baseline), ``engine_torque_request_Nm`` (the engine-torque request the plant evaluation
sends, empty where the driver's map applies: a model optimum has one only where it raises
the torque above the map, a plant-tuned feedforward's is its request on the map) and
``engine_torque_raise`` (that request as a factor over the driver's map, 1: the map).
A model optimum's table ends :data:`~shiftlab.control.plant_eval.HANDBACK_S` after its
optimized window, over which the curves return to the baseline calibration.  The
reduction, the pressures and their leads are the plant mapping of
:func:`shiftlab.control.plant_eval.to_commands` (the result's
:class:`~shiftlab.control.plant_eval.CommandMapping`); for a plant-tuned feedforward all
four curves are its own phase commands (:func:`shiftlab.control.plant_tune.commands`).
The DCM file states how each curve was made (:func:`mapping_description`).

**DCM-style text** (``calibration.dcm``), an ASAM CDF/DCM 2.0-like subset::

    KONSERVIERUNG_FORMAT 2.0

    KENNLINIE <name> <n>
      LANGNAME "<description>"
      EINHEIT_X "s"
      EINHEIT_W "<unit>"
      ST/X <x1> <x2> ... (at most 6 values per line, lines repeated)
      WERT <w1> <w2> ...
    END

One KENNLINIE (curve) per exported signal: ``SHIFT12_ENG_TQ_REDN`` (-),
``SHIFT12_ONC_PRES_CMD`` (bar), ``SHIFT12_OFG_PRES_CMD`` (bar), ``SHIFT12_ENG_TQ`` (Nm),
and ``SHIFT12_ENG_TQ_RAISE`` (-, the factor over the driver's map, 1 where the map
applies) when the commands raise the torque above the map.  The curves are linear
between their points; a controller holds the last value after the axis ends (the table
ends where the commands are the baseline calibration's again).
Comment lines start with ``*``.  :func:`read_dcm` parses this subset back.

**JSON sidecar** (``calibration.json``, :func:`calibration_sidecar`): the CSV's columns
for scripts and calibration tools, as the shift files' sidecars are for data: each
column's unit, DCM curve and the lead already applied (``lead_s``), the axis
(interpolation, points, thinning), the command mapping and the baseline kept.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from shiftlab.errors import DataError

CURVES = {
    "SHIFT12_ENG_TQ": ("engine_torque_Nm", "Nm", "engine torque target, 1-2 upshift"),
    "SHIFT12_ENG_TQ_REDN": ("engine_torque_reduction", "-",
                            "engine torque reduction vs map, 1-2 upshift"),
    "SHIFT12_ONC_PRES_CMD": ("oncoming_pressure_cmd_bar", "bar",
                             "on-coming clutch pressure command, 1-2 upshift"),
    "SHIFT12_OFG_PRES_CMD": ("offgoing_pressure_cmd_bar", "bar",
                             "off-going clutch pressure command, 1-2 upshift"),
}


#: the raise over the driver's map, written when the commands raise the torque above it
#: (a fill-in): a factor, 1 where the map applies, so it interpolates like the others
RAISE_CURVE = "SHIFT12_ENG_TQ_RAISE"

#: values below this (bar, or a fraction of the map torque) are written as 0
RESIDUE = 1e-6


def calibration_table(result, mapping=None):
    """pandas DataFrame of the calibration (columns above) on the command grid τ ≥ 0."""
    import pandas as pd

    from .plant_eval import (
        HANDBACK_S,
        CommandMapping,
        handback,
        map_target,
        raise_gain,
        to_commands,
        window_end,
    )

    m = mapping or CommandMapping.for_result(result)
    c = to_commands(result, m)
    ff = getattr(result, "feedforward", None)
    keep = c.time >= 0
    if not ff:  # a model optimum's table ends where its commands are the baseline's again
        t_end = window_end(result)
        keep &= c.time <= t_end + HANDBACK_S + 1e-9
    tau = c.time[keep]
    at = c.at(tau)
    red = at["torque_reduction"]
    T = float(result.scales.get("torque_Nm", 500.0))
    if ff:  # plant-tuned feedforward: its request, less its reduction
        eng = at["engine_torque_request_Nm"] * (1.0 - red)
        from .plant_tune import FeedforwardParams, boost

        raise_ = 1.0 + boost(FeedforwardParams.from_dict(ff).applied(), tau)
    else:  # the optimum's engine torque (a raised one maps to a request on the plant's
        # map at its driver demand, which is not this shift's level: control.json's is);
        # after the window it goes with the commands' scale of the map torque back to the
        # baseline's: torque = (map torque at the window's end) x scale
        t, _, target = map_target(result, m)
        eng = np.interp(tau, t, result.profiles["engine_torque"]) * T
        s_end = max(float(np.interp(t_end, t, target)), 1.0 - m.max_reduction)
        w = handback(tau, t_end)
        scale = (1.0 - w) * s_end + w * (1.0 - red)
        eng = np.where(w > 0, float(np.interp(t_end, t, result.profiles["engine_torque"]))
                       * T / s_end * scale, eng)
        raise_ = raise_gain(m, tau, t, target, t_end)
    def clean(x):  # interpolation residue (1e-9 bar, 3e-9 of a reduction) is zero
        x = np.asarray(x, float)
        return np.where(np.abs(x) < RESIDUE, 0.0, x)

    return pd.DataFrame({
        "time_since_shift_command_s": tau, "engine_torque_Nm": eng,
        "engine_torque_reduction": clean(red),
        "oncoming_pressure_cmd_bar": clean(at["oncoming_pressure_cmd_bar"]),
        "offgoing_pressure_cmd_bar": clean(at["offgoing_pressure_cmd_bar"]),
        # what the plant evaluation sends as the engine-torque request (NaN, an empty CSV
        # cell: the driver's map); a model optimum has one only where it raises the torque
        "engine_torque_request_Nm": at["engine_torque_request_Nm"],
        # the same as a factor over the driver's map (1: the map), capped at full load by
        # the request: what a controller that scales its map takes
        "engine_torque_raise": raise_,
    })


def _rows(label, values, per_line=6):
    out = []
    for i in range(0, len(values), per_line):
        out.append(f"  {label} " + " ".join(f"{v:.6g}" for v in values[i:i + per_line]))
    return out


def raises(table) -> bool:
    """True where the table's commands raise the engine torque above the driver's map
    somewhere (then the DCM has the :data:`RAISE_CURVE`)."""
    if "engine_torque_raise" not in table:
        return False
    return bool(np.any(np.asarray(table["engine_torque_raise"], float) > 1.0 + 1e-9))


def write_dcm(table, path, comments=()) -> Path:
    """Write the DCM-style text file (format in the module docstring); ``comments``: more
    header lines (``*`` comments)."""
    from shiftlab.atomic import replace_atomic

    text = dcm_text(table, comments)
    return replace_atomic(Path(path), lambda f: f.write(text), mode="w")


def dcm_text(table, comments=()) -> str:
    """The DCM-style text of ``table`` (:func:`write_dcm`)."""
    lines = ["* shiftlab feedforward calibration (time since shift command)",
             "* curves are linear between their points; after the last, hold its value",
             *(f"* {c}" for c in comments), "KONSERVIERUNG_FORMAT 2.0", ""]
    x = np.asarray(table["time_since_shift_command_s"], float)
    curves = dict(CURVES)
    if raises(table):  # a raise over the map (a fill-in): its factor curve
        curves[RAISE_CURVE] = ("engine_torque_raise", "-",
                               "engine torque raise over the driver's map (1: the map, "
                               "capped at full load), 1-2 upshift")
    for name, (col, unit, desc) in curves.items():
        w = np.asarray(table[col], float)
        lines += [f"KENNLINIE {name} {x.size}", f'  LANGNAME "{desc}"', '  EINHEIT_X "s"',
                  f'  EINHEIT_W "{unit}"', *_rows("ST/X", x), *_rows("WERT", w), "END", ""]
    return "\n".join(lines)


def read_dcm(path) -> dict[str, dict]:
    """Parse the DCM subset: {name: {"x": array, "values": array, "unit": str, "x_unit":
    str}}.  A damaged file is refused by line: a block not closed by END (a truncated
    file, or a KENNLINIE inside another), counts that do not match, numbers that do not
    parse, an axis that does not increase."""
    out, cur = {}, None
    n = 0
    for n, raw in enumerate(Path(path).read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("*") or line.startswith("KONSERVIERUNG"):
            continue
        tok = line.split()
        if tok[0] == "KENNLINIE":
            if cur is not None:
                raise DataError(f"{path}:{n}: KENNLINIE inside {cur['name']}, whose block "
                                "has no END; the file is damaged: write it again")
            if len(tok) != 3 or not tok[2].isdigit():
                raise DataError(f"{path}:{n}: KENNLINIE needs a name and a count")
            cur = {"name": tok[1], "n": int(tok[2]), "x": [], "values": [], "unit": "",
                   "x_unit": ""}
        elif cur is None:
            raise DataError(f"{path}:{n}: `{tok[0]}` outside a KENNLINIE block")
        elif tok[0] in ("ST/X", "WERT"):
            try:
                vals = [float(v) for v in tok[1:]]
            except ValueError:
                raise DataError(f"{path}:{n}: {tok[0]} of {cur['name']} has a value that is "
                                f"not a number: {line!r}") from None
            cur["x" if tok[0] == "ST/X" else "values"] += vals
        elif tok[0] in ("EINHEIT_W", "EINHEIT_X"):
            unit = line.split(None, 1)[1].strip('"') if len(tok) > 1 else ""
            cur["unit" if tok[0] == "EINHEIT_W" else "x_unit"] = unit
        elif tok[0] == "END":
            if not len(cur["x"]) == len(cur["values"]) == cur["n"]:
                raise DataError(f"{path}:{n}: {cur['name']} has {len(cur['x'])} ST/X and "
                                f"{len(cur['values'])} WERT values, expected {cur['n']}")
            x = np.array(cur["x"])
            if np.any(np.diff(x) <= 0):
                k = int(np.argmax(np.diff(x) <= 0))
                raise DataError(f"{path}:{n}: the axis of {cur['name']} does not increase "
                                f"(ST/X {x[k]:g} then {x[k + 1]:g})")
            out[cur["name"]] = {"x": x, "values": np.array(cur["values"]),
                                "unit": cur["unit"], "x_unit": cur["x_unit"]}
            cur = None
    if cur is not None:
        raise DataError(f"{path}:{n}: the file ends inside {cur['name']} (no END): it is "
                        "truncated; write it again")
    return out


#: how far a reduced axis may let each curve's linear interpolation stray from the full
#: table (:func:`reduce_axis`): in the curve's unit
AXIS_TOLERANCE = {"engine_torque_Nm": 1.0, "engine_torque_reduction": 0.005,
                  "oncoming_pressure_cmd_bar": 0.02, "offgoing_pressure_cmd_bar": 0.02,
                  "engine_torque_raise": 0.005}


def reduce_axis(table, max_points: int):
    """(table on at most ``max_points`` of its axis points, largest deviation per curve):
    the points a controller's curve can hold (TCU curves have 8-32), chosen greedily -
    from the two ends, the point where a curve's linear interpolation strays most,
    relative to :data:`AXIS_TOLERANCE`, is added until every curve is within its
    tolerance or the count is reached.  Values at the kept points are the table's own."""
    x = np.asarray(table["time_since_shift_command_s"], float)
    cols = [c for c in AXIS_TOLERANCE if c in table]
    Y = np.column_stack([np.asarray(table[c], float) for c in cols])
    tol = np.array([AXIS_TOLERANCE[c] for c in cols])
    keep = {0, x.size - 1}
    while True:
        k = np.array(sorted(keep))
        err = np.abs(np.column_stack([np.interp(x, x[k], Y[k, j]) for j in range(Y.shape[1])])
                     - Y)
        worst = np.max(err / tol, axis=1)
        i = int(np.argmax(worst))
        if worst[i] <= 1.0 or len(keep) >= max_points:
            break
        keep.add(i)
    return table.iloc[k].reset_index(drop=True), {
        c: float(v) for c, v in zip(cols, np.max(err, axis=0), strict=True)}


class CalibrationFiles(NamedTuple):
    """What :func:`export_calibration` writes: it unpacks as ``(csv, dcm)``; ``sidecar``
    is the JSON that describes the CSV's columns (:func:`calibration_sidecar`)."""

    csv: Path
    dcm: Path

    @property
    def sidecar(self) -> Path:
        return self.csv.with_suffix(".json")


def export_calibration(result, folder, mapping=None,
                       max_points: int | None = None) -> CalibrationFiles:
    """Write ``calibration.csv``, ``calibration.dcm`` and ``calibration.json`` (the CSV's
    columns: units, leads, interpolation; :func:`calibration_sidecar`) into ``folder``;
    ``max_points`` (``[control] calibration_points``): at most that many axis points
    (:func:`reduce_axis`; None: every point of the commands)."""
    from shiftlab.atomic import json_text, replace_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tab = calibration_table(result, mapping)
    notes, n_full, dev = [], len(tab), None
    if max_points is not None and len(tab) > max_points:
        tab, dev = reduce_axis(tab, max_points)
        notes = [f"axis: {len(tab)} of the commands' {n_full} points; linear interpolation "
                 "strays from the full curves by at most " + ", ".join(
                     f"{v:.3g} ({k})" for k, v in dev.items())]
    from .plant_eval import baseline_description

    # all three made first, then each written whole (temp file, rename): a failure
    # leaves no new table beside an earlier run's sidecar
    csv = tab.to_csv(index=False, float_format="%.6g")
    dcm = dcm_text(tab, comments=[
        f"on-coming fill and off-going pressure kept from {baseline_description(result)}",
        *notes, *mapping_description(result, mapping)])
    side = json_text(calibration_sidecar(result, tab, mapping, n_full=n_full,
                                         deviation=dev)) + "\n"
    files = CalibrationFiles(folder / "calibration.csv", folder / "calibration.dcm")
    for path, text in ((files.csv, csv), (files.dcm, dcm), (files.sidecar, side)):
        replace_atomic(path, lambda f, text=text: f.write(text), mode="w")
    return files


#: each CSV column's unit, DCM curve (None: CSV only) and meaning
COLUMNS = {
    "time_since_shift_command_s": ("s", None, "the axis: time since the shift command"),
    **{col: (("N*m" if unit == "Nm" else unit), name, text)
       for name, (col, unit, text) in CURVES.items()},
    "engine_torque_request_Nm": ("N*m", None, "the engine-torque request the plant "
                                 "evaluation sends; empty (null): the driver's map applies"),
    "engine_torque_raise": ("-", RAISE_CURVE, "the request as a factor over the driver's "
                            "map (1: the map)"),
}


def column_leads(result, mapping=None) -> dict[str, float]:
    """How early [s] each column is already sent: its value at τ is what to command at
    τ, made from the profile at τ + lead (0: no lead)."""
    from .plant_eval import CommandMapping

    m = mapping or CommandMapping.for_result(result)
    ff = getattr(result, "feedforward", None)
    if ff:  # the phase feedforward's own commands: only its request leads
        from .plant_tune import FeedforwardParams

        lead = FeedforwardParams.from_dict(ff).applied().request_lead_s
        return {"engine_torque_Nm": lead, "engine_torque_reduction": 0.0,
                "oncoming_pressure_cmd_bar": 0.0, "offgoing_pressure_cmd_bar": 0.0,
                "engine_torque_request_Nm": lead, "engine_torque_raise": lead}
    return {"engine_torque_Nm": 0.0, "engine_torque_reduction": m.reduction_lead_s,
            "oncoming_pressure_cmd_bar": m.oncoming_lead_s, "offgoing_pressure_cmd_bar": 0.0,
            "engine_torque_request_Nm": m.request_lead_s,
            "engine_torque_raise": m.request_lead_s}


def lead_notes(result) -> dict[str, str]:
    """Where each column's lead (:func:`column_leads`) applies, in words."""
    if getattr(result, "feedforward", None):
        boost = ("the boost's timing only: the map torque at the engine's speed and the "
                 "reduction (lead 0) are not led")
        return {"engine_torque_Nm": boost, "engine_torque_request_Nm": boost,
                "engine_torque_raise": boost}
    back = "; over the hand-back after the window blended into the baseline's (no lead)"
    return {"oncoming_pressure_cmd_bar": "after the fill's end (up to it the baseline's fill,"
                                         " no lead)" + back,
            "engine_torque_reduction": "from the command to the window's end" + back,
            "engine_torque_request_Nm": "where the profile raises the torque above the map",
            "engine_torque_raise": "where the profile raises the torque above the map"}


def calibration_sidecar(result, table, mapping=None, n_full: int | None = None,
                        deviation: dict | None = None) -> dict:
    """The JSON beside calibration.csv (``format`` "shiftlab-calibration"): per column its
    unit, DCM curve, lead already applied [s] and meaning; the axis (linear
    interpolation, the last value held after it; ``reduced_from``/``max_deviation``
    where ``[control] calibration_points`` thinned it); the command mapping and the
    baseline the curves keep; the DCM comments (:func:`mapping_description`)."""
    from dataclasses import asdict

    from .plant_eval import CommandMapping, baseline_description, window_end

    m = mapping or CommandMapping.for_result(result)
    ff = getattr(result, "feedforward", None)
    leads, where = column_leads(result, m), lead_notes(result)
    x = np.asarray(table["time_since_shift_command_s"], float)
    cols = {}
    for c in table.columns:
        unit, curve, text = COLUMNS[c]
        if curve == RAISE_CURVE and not raises(table):
            curve = None  # written to the DCM only where the commands raise the torque
        cols[c] = {"unit": unit, "dcm_curve": curve, "lead_s": leads.get(c, 0.0),
                   "description": text}
        if leads.get(c) and c in where:
            cols[c]["lead_applies"] = where[c]
    return {
        "format": "shiftlab-calibration", "version": 1,
        "table": "calibration.csv", "dcm": "calibration.dcm",
        "axis": {"column": "time_since_shift_command_s", "unit": "s", "points": int(x.size),
                 "first_s": float(x[0]), "last_s": float(x[-1]), "interpolation": "linear",
                 "after_last_point": "hold the last value (the baseline calibration's)",
                 "reduced_from": None if deviation is None else int(n_full),
                 "max_deviation": deviation},
        "columns": cols,
        "source": {"kind": "plant-tuned feedforward" if ff else "model optimum",
                   "optimized_window_end_s": None if ff else float(window_end(result)),
                   "baseline": baseline_description(result)},
        "mapping": asdict(m),
        "notes": mapping_description(result, m),
    }


def mapping_description(result, mapping=None) -> list[str]:
    """How the table's columns were made from the result, one line each (DCM comments)."""
    from .plant_eval import HANDBACK_S, CommandMapping, window_end

    m = mapping or CommandMapping.for_result(result)
    ff = getattr(result, "feedforward", None)
    if ff:  # the phase feedforward's own commands (plant_tune.commands)
        from .plant_tune import FeedforwardParams

        f = FeedforwardParams.from_dict(ff).applied()
        return [
            f"SHIFT12_ENG_TQ: the plant-tuned feedforward's engine torque: its request on the "
            f"reference plant's engine map at {m.throttle_pct:g} % driver demand, raised "
            f"{100 * f.boost:.0f} % at {f.boost_start_s:.3f}-{f.boost_end_s:.3f} s, sent "
            f"{1e3 * f.request_lead_s:.0f} ms early, less SHIFT12_ENG_TQ_REDN's reduction: "
            "use it or SHIFT12_ENG_TQ_REDN, not both",
            f"SHIFT12_ENG_TQ_REDN: the feedforward's reduction, {100 * f.reduction_depth:.0f} % "
            f"of the map torque from {f.torque_phase_end_s:.3f} to {f.reduction_end_s:.3f} s",
            f"SHIFT12_ONC_PRES_CMD: the feedforward's phases on the plant's calibration shape: "
            f"torque phase {f.torque_phase_start_s:.3f}-{f.torque_phase_end_s:.3f} s to "
            f"{f.oncoming_tp_end_bar:.2f} bar, inertia phase at {f.inertia_bar:.2f} bar, lock "
            f"ramp from {f.lock_start_s:.3f} s over {f.lock_ramp_s:.3f} s"]
    t_end = window_end(result)
    return [("SHIFT12_ENG_TQ: the optimized engine torque of control.json (profile "
             f"engine_torque x {float(result.scales.get('torque_Nm', 500.0)):g} N*m), no "
             "lead; it includes the reduction: use it or SHIFT12_ENG_TQ_REDN, not both"),
            (f"the optimized window ends at {t_end:g} s; over {HANDBACK_S:g} s after it the "
             "curves return to the baseline calibration, where the table ends"),
            f"SHIFT12_ENG_TQ_REDN: fraction of the engine-map torque (the reference "
            f"plant's map at {m.throttle_pct:g} % driver demand), sent "
            f"{1e3 * m.reduction_lead_s:.0f} ms early",
            f"SHIFT12_ONC_PRES_CMD: model clutch torque / {m.clutch_gain_Nm_per_bar:g} N*m/bar "
            f"+ {m.return_spring_bar:g} bar, sent {1e3 * m.oncoming_lead_s:.0f} ms early, "
            f"clipped to 0-{m.line_pressure_bar:g} bar"]

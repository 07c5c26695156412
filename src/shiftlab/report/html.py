"""``shiftlab report DIR``: one self-contained HTML file from a run folder.

Reads what the run wrote (``config.toml``, ``data_summary.json``, ``*/result.json``,
``*/validation.json``, ``*/control.json``, ``*/evaluation.json`` and every PNG figure) and writes
``DIR/report.html`` with the figures embedded (base64), so the file can be mailed as is;
each figure follows the section of the step that wrote it (the folder of its result), and
the results of one kind appear in the order the run wrote them.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from shiftlab.errors import DataError

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1100px;color:#222;line-height:1.4}
h1{border-bottom:2px solid #345;padding-bottom:.2em}h2{color:#345;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eef2f6}td:first-child,th:first-child{text-align:left}
table.metrics td:nth-child(2){text-align:left;color:#555}
img{max-width:100%;border:1px solid #ddd;margin:.4em 0}
pre{background:#f6f8fa;padding:.8em;overflow-x:auto;font-size:.85em}
.warn{color:#a40}.ok{color:#070}.small{color:#666;font-size:.85em}
"""


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, bool) or v is None:
        return str(v)
    return html.escape(str(v))


def table(rows: list[dict], columns: list[str] | None = None) -> str:
    """An HTML table from a list of dicts (columns from the first row by default)."""
    if not rows:
        return "<p class=small>(none)</p>"
    columns = columns or list(rows[0])
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{_fmt(r.get(c, ''))}</td>" for c in columns) + "</tr>"
        for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _img(path: Path, run: Path | None = None) -> str:
    """The figure inline, captioned with its path in the run folder (two steps' figures
    of one name, e.g. convergence.png, stay apart)."""
    b64 = base64.b64encode(path.read_bytes()).decode()
    cap = str(path.relative_to(run)) if run is not None else path.name
    return (f'<figure><img alt="{html.escape(path.stem)}" src="data:image/png;base64,{b64}">'
            f"<figcaption class=small>{html.escape(cap)}</figcaption></figure>")


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e}); rerun the step that wrote it") from None


def _fit_section(name: str, res: dict) -> str:
    out = [f"<h3>{html.escape(name)}: model <code>{html.escape(str(res.get('model')))}</code>"
           f"</h3><p>status <b>{_fmt(res.get('status'))}</b>, cost {_fmt(res.get('cost'))}, "
           f"{_fmt(res.get('iterations'))} iterations"
           + (f", {res['timings']['total_s']:.1f} s" if isinstance(res.get("timings"), dict)
              and "total_s" in res["timings"] else "") + "</p>"]
    for split in ("train", "validate"):
        per = (res.get("fit") or {}).get(split) or {}
        if per:
            rows = [{"shift": f, **{c: v for c, v in ch.items()}} for f, ch in per.items()]
            out.append(f"<p>NRMSE fit [%] — {split}</p>" + table(rows))
    theta = res.get("theta") or {}
    ci = res.get("confidence_intervals") or res.get("ci") or {}
    free = res.get("free")
    if theta:
        rows = []
        for k, v in theta.items():
            r = {"parameter": k, "value": v}
            if isinstance(free, list) and k not in free:  # held at its value, not fitted
                r["95% CI low"] = r["95% CI high"] = "fixed"
            elif isinstance(ci, dict) and k in ci and isinstance(ci[k], (list, tuple)):
                r["95% CI low"], r["95% CI high"] = (
                    "unbounded" if c is None else c for c in ci[k][:2])  # null: not finite
            rows.append(r)
        out.append("<details><summary>parameters (95 % CI: Gauss-Newton; fixed: not "
                   "fitted; unbounded: a flat direction of the cost)</summary>"
                   + table(rows) + "</details>")
    for w in res.get("warnings") or []:
        out.append(f"<p class=warn>{html.escape(str(w))}</p>")
    return "\n".join(out)


def _validation_section(name: str, v: dict) -> str:
    """``shiftlab validate``'s validation.json: a saved fit scored on later shifts."""
    out = [f"<h3>{html.escape(name)}: fit <code>{html.escape(str(v.get('fit')))}</code></h3>"
           f"<p>model <code>{html.escape(str(v.get('model')))}</code>, the fit's status "
           f"<b>{_fmt(v.get('fit_status'))}</b></p>"]
    per = v.get("validate") or {}
    if per:
        rows = [{"shift": f, **dict(ch)} for f, ch in per.items()]
        out.append("<p>NRMSE fit [%] — held-out shifts</p>" + table(rows))
    gains = v.get("gains") or {}
    if gains:
        rows = [{"shift": f, **dict(g)} for f, g in gains.items()]
        out.append("<p>engine-torque gains, calibrated on each shift's pre-command "
                   "window</p>" + table(rows))
    for w in v.get("warnings") or []:
        out.append(f"<p class=warn>{html.escape(str(w))}</p>")
    return "\n".join(out)


def _control_section(name: str, res: dict) -> str:
    keys = ["status", "iterations", "cost_initial", "cost_final"]
    row = {k: res.get(k) for k in keys}
    if res.get("cost_initial") and res.get("cost_final") is not None:  # null: not finite
        row["J_final / J_initial"] = res["cost_final"] / res["cost_initial"]
    out = f"<h3>{html.escape(name)}</h3><p>on the identified model (eq. (12))</p>" + table([row])
    pt = res.get("plant_tune") or {}
    if res.get("feedforward") and pt:  # Figs. 4-5 below are not what the table holds
        out += ("<p>" + html.escape(
            f"plant-robust feedforward (start {pt.get('start')}): mean cost over "
            f"{pt.get('shifts')} plant variations {_fmt(pt.get('cost_initial'))} → "
            f"{_fmt(pt.get('cost_final'))}. The calibration table and the plant evaluation "
            "are this feedforward; Figs. 4-5 show the model optimum it started from.")
            + "</p>")
    return out


#: what each plant metric is, with its unit (:mod:`shiftlab.metrics.shift_quality`)
METRIC_MEANING = {
    "shift_time_s": "shift command to synchronisation [s]",
    "fill_time_s": "command to on-coming fill end (torque-phase start) [s]",
    "torque_phase_s": "fill end to off-going release [s]",
    "inertia_phase_s": "off-going release to synchronisation [s]",
    "torque_dip_Nm": "pre-shift propshaft torque minus its torque-phase minimum [N·m]",
    "overshoot_Nm": "propshaft torque peak after sync above its post-shift level [N·m]",
    "peak_jerk_m_s3": "peak |jerk| of the vehicle over the shift [m/s³]",
    "rms_jerk_m_s3": "RMS jerk of the vehicle over the shift [m/s³]",
    "vdv_m_s175": "vibration dose value, ISO 2631-1 Wd-weighted [m/s^1.75]",
    "clutch_energy_J": "energy dissipated in both clutches [J]",
    "flare": "shifts with a flare: turbine speed above R1 × propshaft speed + 50 rpm "
             "before sync [% of shifts]",
    "tie_up": "shifts with a tie-up: propshaft torque below R2 × turbine torque − margin "
              "in the torque phase [% of shifts]",
}


def _evaluation_section(name: str, ev: dict) -> str:
    from shiftlab.metrics.shift_quality import SHARE_METRICS  # (scipy: not at import)

    b, o = (ev.get("baseline") or {}).get("mean") or {}, (ev.get("optimized") or {}).get(
        "mean") or {}
    rows = []
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    for k in b:
        bv, ov = b.get(k), o.get(k)
        r = {"metric": k, "meaning": METRIC_MEANING.get(k, ""), "baseline": bv, "optimized": ov}
        if k in SHARE_METRICS and num(bv) and num(ov):  # a share: %, change in points
            r["baseline"], r["optimized"] = f"{100 * bv:.0f} %", f"{100 * ov:.0f} %"
            r["change"] = f"{100 * (ov - bv):+.0f} points"
        elif num(bv) and num(ov) and bv:
            r["change"] = f"{100.0 * (ov - bv) / abs(bv):+.1f} %"
        rows.append(r)
    n = len((ev.get("baseline") or {}).get("per_shift") or [])
    paired = (ev.get("optimized") or {}).get("n_paired", n)  # the means' variations
    what = (f"mean over {paired} plant shifts" + (f" of {n} (the others did not simulate)"
                                                   if paired != n else "")
            + " (lower is better throughout)")
    op = ev.get("operating_point") or {}
    if op.get("throttle_pct") is not None and op.get("shift_speed_kmh") is not None:
        what += (f"; variations around {op['throttle_pct']:.3g} % throttle, shift at "
                 f"{op['shift_speed_kmh']:.3g} km/h")
    if ev.get("baseline_calibration"):
        what += f"; baseline: {ev['baseline_calibration']}"
    return (f"<h3>{html.escape(name)}</h3><p>{html.escape(what)}</p>"
            + table(rows, ["metric", "meaning", "baseline", "optimized", "change"]).replace(
                "<table>", "<table class=metrics>", 1))


def _label(path: Path, run: Path) -> str:
    """A result's heading: its folder relative to the run folder (the run folder's own
    name for a result at its top)."""
    rel = str(path.parent.relative_to(run))
    return run.resolve().name if rel == "." else rel


def _written_order(path: Path):
    """Results in the order the run wrote them (the demo's converter fit, Fig. 2, before
    its Fig. 3 fit, whose folder sorts first by name); the path breaks ties."""
    return (path.stat().st_mtime_ns, str(path))


def write_report(run_dir, out: Path | None = None, title: str = "shiftlab report") -> Path:
    """Write ``run_dir/report.html`` (or ``out``) and return its path."""
    run = Path(run_dir)
    if run.is_file():
        raise DataError(f"{run}: is a file; pass the --out folder of a shiftlab run (e.g. "
                        f"{run.parent})")
    if not run.is_dir():
        raise DataError(f"{run}: no such run folder; pass the --out folder of a shiftlab run")
    parts = [f"<h1>{html.escape(title)}</h1><p class=small>run folder: "
             f"{html.escape(str(run.resolve()))}</p>"]
    cfg = run / "config.toml"
    if cfg.exists():
        text = cfg.read_bytes().decode("utf-8", errors="replace")  # shown, not parsed
        parts.append("<h2>Configuration</h2><pre>" + html.escape(text) + "</pre>")
    used: set[Path] = set()

    def figures_of(folder: Path) -> list[str]:
        """The figures written into ``folder`` (not its sub-folders), Figs. first, shown
        with the section of the step that wrote them."""
        pngs = sorted((f for f in folder.glob("*.png") if f not in used),
                      key=lambda f: (not f.name.startswith("fig"), f.name))
        used.update(pngs)
        return [_img(f, run) for f in pngs]

    summary = run / "data_summary.json"
    if summary.exists():
        s = _load(summary)
        shifts = s.get("shifts", []) if isinstance(s, dict) else None
        if not (isinstance(shifts, list) and all(isinstance(r, dict) for r in shifts)):
            raise DataError(f"{summary}: `shifts` must be a list of rows (objects); rerun "
                            "`shiftlab demo`")
        parts.append("<h2>Data</h2>" + table(shifts))
        parts += figures_of(run)
    for heading, name, section in (("Identification", "result.json", _fit_section),
                                   ("Validation on later shifts", "validation.json",
                                    _validation_section),
                                   ("Feedforward optimization", "control.json",
                                    _control_section),
                                   ("Evaluation on the plant", "evaluation.json",
                                    _evaluation_section)):
        found = sorted(run.rglob(name), key=_written_order)
        if found:
            parts.append(f"<h2>{heading}</h2>")
        for p in found:
            d = _load(p)
            try:
                if not isinstance(d, dict):
                    raise TypeError(f"a JSON {type(d).__name__}, not an object")
                parts.append(section(_label(p, run), d))
            except (AttributeError, TypeError, KeyError, ValueError, IndexError) as e:
                raise DataError(f"{p}: not the {name} a shiftlab step writes ({e}); rerun "
                                "the step that wrote it") from None
            parts += figures_of(p.parent)
    rest = [p for p in sorted(run.rglob("*.png")) if p not in used]
    if rest:
        parts.append("<h2>Other figures</h2>" if used else "<h2>Figures</h2>")
        parts += [_img(p, run) for p in rest]
    if len(parts) == 1:
        raise DataError(f"{run}: nothing to report (no result.json, control.json, "
                        "evaluation.json or figures); run `shiftlab demo` or a step first")
    doc = (f"<!doctype html><html><head><meta charset=utf-8><title>{html.escape(title)}"
           f"</title><style>{_CSS}</style></head><body>{''.join(parts)}</body></html>")
    out = Path(out) if out else run / "report.html"
    if out.is_dir():
        raise DataError(f"{out}: is a folder, where the report would be written; move it "
                        "away or pass another output file")
    from shiftlab.atomic import write_bytes_atomic

    write_bytes_atomic(out, doc.encode("utf-8"))  # no half-written report, no temp left
    return out

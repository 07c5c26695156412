"""``shiftlab report DIR``: one self-contained HTML file from a run folder.

Reads what the run wrote (``config.toml``, ``data_summary.json``, ``*/result.json``,
``*/control.json``, ``*/evaluation.json`` and every PNG figure) and writes
``DIR/report.html`` with the figures embedded (base64), so the file can be mailed as is.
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
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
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
    if theta:
        rows = []
        for k, v in theta.items():
            r = {"parameter": k, "value": v}
            if isinstance(ci, dict) and k in ci and isinstance(ci[k], (list, tuple)):
                r["95% CI low"], r["95% CI high"] = ci[k][0], ci[k][1]
            rows.append(r)
        out.append("<details><summary>parameters</summary>" + table(rows) + "</details>")
    for w in res.get("warnings") or []:
        out.append(f"<p class=warn>{html.escape(str(w))}</p>")
    return "\n".join(out)


def _control_section(name: str, res: dict) -> str:
    keys = ["status", "iterations", "cost_initial", "cost_final"]
    row = {k: res.get(k) for k in keys}
    if res.get("cost_initial") and res.get("cost_final") is not None:  # null: not finite
        row["J_final / J_initial"] = res["cost_final"] / res["cost_initial"]
    return f"<h3>{html.escape(name)}</h3>" + table([row])


def _evaluation_section(name: str, ev: dict) -> str:
    b, o = (ev.get("baseline") or {}).get("mean") or {}, (ev.get("optimized") or {}).get(
        "mean") or {}
    rows = []
    for k in b:
        bv, ov = b.get(k), o.get(k)
        r = {"metric": k, "baseline": bv, "optimized": ov}
        if isinstance(bv, (int, float)) and isinstance(ov, (int, float)) and bv:
            r["change %"] = 100.0 * (ov - bv) / abs(bv)
        rows.append(r)
    n = len((ev.get("baseline") or {}).get("per_shift") or [])
    return (f"<h3>{html.escape(name)}</h3><p>mean over {n} plant shifts</p>" + table(rows))


def _label(path: Path, run: Path) -> str:
    """A result's heading: its folder relative to the run folder (the run folder's own
    name for a result at its top)."""
    rel = str(path.parent.relative_to(run))
    return run.resolve().name if rel == "." else rel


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
        parts.append("<h2>Configuration</h2><pre>" + html.escape(cfg.read_text()) + "</pre>")
    summary = run / "data_summary.json"
    if summary.exists():
        s = _load(summary)
        parts.append("<h2>Data</h2>" + table(s.get("shifts", [])) if isinstance(s, dict)
                     else "")
    results = sorted(run.rglob("result.json"))
    if results:
        parts.append("<h2>Identification</h2>")
        parts += [_fit_section(_label(p, run), _load(p)) for p in results]
    controls = sorted(run.rglob("control.json"))
    if controls:
        parts.append("<h2>Feedforward optimization</h2>")
        parts += [_control_section(_label(p, run), _load(p)) for p in controls]
    evals = sorted(run.rglob("evaluation.json"))
    if evals:
        parts.append("<h2>Evaluation on the plant</h2>")
        parts += [_evaluation_section(_label(p, run), _load(p)) for p in evals]
    pngs = sorted(run.rglob("*.png"))
    if pngs:
        parts.append("<h2>Figures</h2>")
        parts += [_img(p, run) for p in pngs]
    if len(parts) == 1:
        raise DataError(f"{run}: nothing to report (no result.json, control.json, "
                        "evaluation.json or figures); run `shiftlab demo` or a step first")
    doc = (f"<!doctype html><html><head><meta charset=utf-8><title>{html.escape(title)}"
           f"</title><style>{_CSS}</style></head><body>{''.join(parts)}</body></html>")
    out = Path(out) if out else run / "report.html"
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(doc)
    tmp.replace(out)
    return out

"""The ablation table: runs' metrics in, the paper's layout out (Markdown, JSON and a PNG bar chart).

Rows are methods, columns AP R40 of 3D boxes on the val split: Easy / Moderate / Hard for Car and
Moderate for Cyclist and Pedestrian where the dataset has them. Each cell is the mean ± the sample
standard deviation (ddof = 1) over the seeds that finished; ``n`` says how many. Gain rows are paired
by seed: the mean ± std of the per-seed differences (minuend − subtrahend), over the seeds where
both finished; a gain "vs its RPN alone" is the full model minus its own first stage in the same run.

The paper's KITTI numbers are printed in a separate table of the Markdown, labelled with their
source; they are never mixed into our rows and never into the JSON's rows.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ._io import atomic_write, write_text_atomic

__all__ = ["COLUMNS", "PAPER", "mean_std", "build_report", "format_markdown", "render_chart", "write_report"]

#: (class, difficulty) of the table's columns, in order (kept where the dataset has the class)
COLUMNS: tuple[tuple[str, str], ...] = (("Car", "easy"), ("Car", "moderate"), ("Car", "hard"),
                                        ("Cyclist", "moderate"), ("Pedestrian", "moderate"))

_ABSTRACT = "paper abstract, arXiv 2201.07070v3 (the official README gives 84.84)"
_README = "official README, github.com/quan-dao/APRO3D-Net (KITTI val, AP R40)"
_BRIEF = "quoted in this project's issue brief; not found in the sources searched, unverified"

#: the paper's KITTI val numbers per experiment: rows of (label, {column key: value}, source)
PAPER: dict[str, tuple[tuple[str, dict[str, float], str], ...]] = {
    "rpn-swap": (
        ("SECOND + RFE (APRO3D-Net)", {"Car/moderate": 84.85}, _ABSTRACT),
        ("SECOND + RFE (APRO3D-Net)", {"Cyclist/moderate": 73.35, "Pedestrian/moderate": 57.00}, _README),
        ("PartA2 (own head)", {"Car/moderate": 79.47}, _BRIEF),
        ("gain: PartA2 + RFE vs PartA2", {"Car/moderate": 3.16}, _BRIEF),
        ("PointRCNN (own head)", {"Car/moderate": 78.63}, _BRIEF),
        ("gain: PointRCNN + RFE vs PointRCNN", {"Car/moderate": 0.38}, _BRIEF),
    ),
    "attention": (("vector attention (the paper's model)", {"Car/moderate": 84.85}, _ABSTRACT),),
    "position-encoding": (("center_and_vertices (the paper's model)", {"Car/moderate": 84.85}, _ABSTRACT),),
    "pooling": (("sequential, 3 repetitions (the paper's model)", {"Car/moderate": 84.85}, _ABSTRACT),),
}


def column_key(cls: str, difficulty: str) -> str:
    return f"{cls}/{difficulty}"


def mean_std(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (ddof = 1); std is None below 2 values, both None for 0."""
    n = len(values)
    if n == 0:
        return None, None
    mean = math.fsum(values) / n
    if n < 2:
        return mean, None
    return mean, math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))


def _ap(metrics: Mapping[str, Any] | None, cls: str, difficulty: str) -> float | None:
    try:
        return float(metrics[cls]["3d"]["R40"][difficulty])
    except (KeyError, TypeError):
        return None


def _read_run(path: Path) -> dict[str, Any]:
    for name, status in (("metrics.json", "ok"), ("error.json", "failed")):
        f = path / name
        if f.is_file():
            try:
                data = json.loads(f.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                return {"status": "failed", "error": f"{f}: unreadable ({exc})"}
            data["status"] = status
            return data
    return {"status": "pending"}


def cpu_seconds(record: Mapping[str, Any]) -> float:
    """A finished run's training CPU time: the trainer's time over all its processes times its torch
    threads (records written before those fields existed: the last process's wall time, one thread)."""
    elapsed = record.get("train_elapsed_seconds")
    if elapsed is None:
        elapsed = record.get("train_seconds") or 0.0
    return float(elapsed) * int(record.get("threads") or 1)


def _cells(per_seed: Mapping[int, float | None]) -> dict[str, Any]:
    vals = {s: v for s, v in per_seed.items() if v is not None}
    mean, std = mean_std(list(vals.values()))
    return {"mean": mean, "std": std, "n": len(vals), "per_seed": {str(s): v for s, v in vals.items()}}


def build_report(experiment, exp_dir: str | os.PathLike, seeds: Sequence[int],
                 meta: Mapping[str, Any] | None = None,
                 run_path: Callable[[str, int], Path] | None = None) -> dict[str, Any]:
    """The report of ``experiment`` (an ``ablation.Experiment``) from the run folders under
    ``exp_dir`` (``<method>/seed<k>/metrics.json`` or ``error.json``) for the given seeds;
    ``run_path(method, seed)`` names another layout (the converged protocol's curve points)."""
    exp_dir = Path(exp_dir)
    seeds = [int(s) for s in seeds]
    if run_path is None:
        run_path = lambda key, s: exp_dir / key / f"seed{s}"  # noqa: E731
    runs = {m.key: {s: _read_run(run_path(m.key, s)) for s in seeds} for m in experiment.methods}
    present = {cls for per in runs.values() for r in per.values() if r["status"] == "ok"
               for cls in (r.get("final") or {})}
    columns = [(c, d) for c, d in COLUMNS if not present or c in present]
    keys = [column_key(c, d) for c, d in columns]

    def stage(key: str, name: str) -> dict[int, dict[str, float | None]]:
        """seed -> column -> AP of one stage of one method (finished runs with that stage only)."""
        out = {}
        for s, r in runs[key].items():
            if r["status"] == "ok" and r.get(name) is not None:
                out[s] = {column_key(c, d): _ap(r[name], c, d) for c, d in columns}
        return out

    def recall(key: str) -> dict[str, dict[str, Any]] | None:
        """set (``proposals``, ``final``) -> IoU threshold -> cells over the seeds that scored recall,
        in percent (class-agnostic, every ground-truth box of val)."""
        scored = {s: r["recall"] for s, r in runs[key].items() if r["status"] == "ok" and r.get("recall")}
        if not scored:
            return None
        out = {}
        for which in ("proposals", "final"):
            per = {s: rec[which]["all"] for s, rec in scored.items() if rec.get(which)}
            if per:
                ths = next(iter(per.values())).keys()
                out[which] = {t: _cells({s: (None if v.get(t) is None else 100.0 * v[t]) for s, v in per.items()})
                              for t in ths}
        return out

    rows = []
    for m in experiment.methods:
        final, first = stage(m.key, "final"), stage(m.key, "first_stage")
        rows.append({
            "kind": "method", "key": m.key, "label": m.label, "n": len(final),
            "seeds": sorted(final),
            "values": {k: _cells({s: v[k] for s, v in final.items()}) for k in keys},
            "first_stage": ({k: _cells({s: v[k] for s, v in first.items()}) for k in keys} if first else None),
            "failed": [{"seed": s, "error": r.get("error", "")} for s, r in runs[m.key].items()
                       if r["status"] == "failed"],
            "pending": [s for s, r in runs[m.key].items() if r["status"] == "pending"],
            "first_stage_errors": [{"seed": s, "error": r["first_stage_error"]} for s, r in runs[m.key].items()
                                   if r["status"] == "ok" and r.get("first_stage_error")],
            "steps": {str(s): r.get("steps") for s, r in runs[m.key].items() if r["status"] == "ok"},
            "train_seconds": {str(s): r.get("train_seconds") for s, r in runs[m.key].items() if r["status"] == "ok"},
            "epochs": {str(s): r.get("epochs") for s, r in runs[m.key].items() if r["status"] == "ok"},
            "recall": recall(m.key),
            "cpu_hours": math.fsum(cpu_seconds(r) for r in runs[m.key].values() if r["status"] == "ok") / 3600.0,
        })
    gains = []
    for g in experiment.gains:
        a = stage(g.minuend, "final")
        b = stage(g.subtrahend, "final") if g.subtrahend is not None else stage(g.minuend, "first_stage")
        paired = sorted(set(a) & set(b))
        values = {}
        for k in keys:
            diffs = {s: (a[s][k] - b[s][k] if a[s][k] is not None and b[s][k] is not None else None)
                     for s in paired}
            values[k] = _cells(diffs)
        gains.append({"kind": "gain", "label": g.label, "minuend": g.minuend, "subtrahend": g.subtrahend,
                      "n": len(paired), "seeds": paired, "values": values})
    return {
        "experiment": experiment.name, "title": experiment.title, "metric": "AP R40, 3D boxes, val split (%)",
        "columns": [{"key": column_key(c, d), "class": c, "difficulty": d} for c, d in columns],
        "seeds": seeds, **dict(meta or {}), "rows": rows, "gains": gains,
    }


# --------------------------------------------------------------------------------------------------
# Markdown


def _fmt(cell: Mapping[str, Any], signed: bool = False) -> str:
    mean, std = cell.get("mean"), cell.get("std")
    if mean is None:
        return "–"
    text = f"{mean:+.2f}" if signed else f"{mean:.2f}"
    return text if std is None else f"{text} ± {std:.2f}"


def _header(cols: Sequence[Mapping[str, str]]) -> str:
    short = {"easy": "Easy", "moderate": "Mod.", "hard": "Hard"}
    return " | ".join(f"{c['class']} {short[c['difficulty']]}" for c in cols)


def _one_line(text: str, limit: int = 140) -> str:
    line = (str(text).strip().splitlines() or [""])[0].replace("|", "\\|")
    return line if len(line) <= limit else line[: limit - 1] + "…"


def _effort(report: Mapping[str, Any]) -> str:
    """What the finished runs actually trained: steps and wall time per run (min–max)."""
    steps = [v for r in report["rows"] for v in r.get("steps", {}).values() if v is not None]
    secs = [v for r in report["rows"] for v in r.get("train_seconds", {}).values() if v is not None]
    if not steps:
        return ""
    span = (lambda lo, hi, f: f(lo) if f(lo) == f(hi) else f"{f(lo)}–{f(hi)}")  # noqa: E731
    return (f" Trained per run: {span(min(steps), max(steps), str)} steps, "
            f"{span(min(secs), max(secs), lambda v: f'{v / 60:.1f}')} min of training.")


def _recall_lines(report: Mapping[str, Any]) -> list[str]:
    """A table of the proposals' and the final boxes' recall per row, where the runs scored it."""
    rows = [r for r in report["rows"] if r.get("recall")]
    if not rows:
        return []
    ths = list(next(iter(rows[0]["recall"].values())).keys())
    head = " | ".join([*(f"proposals {t}" for t in ths), *(f"final {t}" for t in ths)])
    lines = ["", "Recall (%) of every val ground-truth box at 3D IoU thresholds, class-agnostic (OpenPCDet's "
             "`recall_roi` / `recall_rcnn`): the RPN's proposals handed to the refiner, and the final boxes "
             "(one-stage models: final only):", "", f"| method | n | {head} |", "|" + "---|" * (2 + 2 * len(ths))]
    for r in rows:
        cells, n = [], 0
        for which in ("proposals", "final"):
            per = r["recall"].get(which)
            for t in ths:
                cell = per.get(t) if per else None
                cells.append(_fmt(cell) if cell else "–")
                n = max(n, cell["n"] if cell else 0)
        lines.append(f"| {r['label']} | {n} | {' | '.join(cells)} |")
    return lines


def _protocol_lines(report: Mapping[str, Any]) -> list[str]:
    """The protocol paragraph: a converged protocol's budget, slowest row and CPU-hours per row, or a
    warning that a fixed budget says nothing about convergence."""
    p = report.get("protocol")
    if not p:
        return ["Protocol: a fixed budget per run; convergence not checked (`--protocol converged` chooses "
                "the budget from the rows' learning curves).", ""]
    labels = {r["key"]: r["label"] for r in report["rows"]}
    epochs = sorted({v for r in report["rows"] for v in r.get("epochs", {}).values() if v is not None})
    epoch_text = "" if not epochs else f" ({'/'.join(map(str, epochs))} epochs)"
    onset = p["rows"][p["slowest"]]["flat_from"]
    slow = (f"the slowest row, {labels.get(p['slowest'], p['slowest'])}, is flat from there" if onset is not None
            else f"{labels.get(p['slowest'], p['slowest'])} is not flat by the curves' largest budget")
    metric = p["metric"].replace("/", " ").replace("3d", "3D").replace("bev", "BEV")
    hours = ", ".join(f"{r['label']} {r.get('cpu_hours', 0.0):.2f}" for r in report["rows"])
    lines = [f"Protocol **converged**: every row trained **{p['steps']} steps**{epoch_text} of its one-cycle "
             f"schedule, seeds {', '.join(map(str, report['seeds']))}. The budget is the one from which every "
             f"row's {metric} moderate curve stays within {p['flat_ap']:g} AP; {slow} (curves of every row "
             f"at {', '.join(map(str, p['curve_steps']))} steps, seeds "
             f"{', '.join(map(str, p['curve_seeds']))}: `{p['curves']}`). CPU-hours per row (its table "
             f"runs): {hours}; the curves in all: {p['curves_cpu_hours']:.2f}.", ""]
    not_flat = [labels.get(k, k) for k, e in p["rows"].items() if not e["flat"]]
    if not_flat:
        lines += [f"**Not converged**: {', '.join(not_flat)} (marked in the table): their numbers are those of "
                  f"an unfinished curve, not a plateau.", ""]
    if report.get("command"):
        lines += ["Made with:", "", f"    {report['command']}", ""]
    return lines


def format_markdown(report: Mapping[str, Any]) -> str:
    cols = report["columns"]
    keys = [c["key"] for c in cols]
    dataset = report.get("dataset", "?")
    lines = [f"# Ablation `{report['experiment']}` on {dataset}: {report['title']}", "",
             f"{report['metric']}: mean ± sample standard deviation over the seeds that finished "
             f"(n). Budget per run: {report.get('budget', '?')}"
             + "".join(f", `--set {o}`" for o in report.get("overrides", ()))
             + f"; seeds: {', '.join(str(s) for s in report['seeds'])}.{_effort(report)}", "",
             *_protocol_lines(report),
             f"| method | n | {_header(cols)} | notes |", "|" + "---|" * (len(cols) + 3)]
    flatness = (report.get("protocol") or {}).get("rows", {})
    for row in report["rows"]:
        notes = []
        curve = flatness.get(row["key"])
        if curve is not None and not curve["flat"]:
            notes.append(f"curve at {report['protocol']['steps']} steps: {curve['verdict']}")
        if row["failed"]:
            seeds = ", ".join(str(f["seed"]) for f in row["failed"])
            notes.append(f"**failed** (seed {seeds}): {_one_line(row['failed'][0]['error'])}")
        if row["pending"]:
            notes.append(f"not run yet (seed {', '.join(str(s) for s in row['pending'])})")
        if row["first_stage_errors"]:
            notes.append(f"RPN alone not scored: {_one_line(row['first_stage_errors'][0]['error'])}")
        if row["n"] == 0 and row["failed"]:
            cells = ["failed"] * len(keys)
        else:
            cells = [_fmt(row["values"][k]) for k in keys]
        lines.append(f"| {row['label']} | {row['n']} | {' | '.join(cells)} | {'; '.join(notes)} |")
    rpn_rows = [row for row in report["rows"] if row["first_stage"]]
    if rpn_rows:
        lines += ["", "The RPN alone (the first stage of the same runs, its own post-processing):", "",
                  f"| RPN of | n | {_header(cols)} |", "|" + "---|" * (len(cols) + 2)]
        for row in rpn_rows:
            n = max(row["first_stage"][k]["n"] for k in keys)
            lines.append(f"| {row['label']} | {n} | {' | '.join(_fmt(row['first_stage'][k]) for k in keys)} |")
    if report["gains"]:
        lines += ["", "Gains in AP points, paired by seed (mean ± std of the per-seed differences):", "",
                  f"| gain | n | {_header(cols)} |", "|" + "---|" * (len(cols) + 2)]
        for g in report["gains"]:
            unflat = [k for k in (g["minuend"], g["subtrahend"]) if k in flatness and not flatness[k]["flat"]]
            label = g["label"] + (" (**a row not flat**)" if unflat else "")
            lines.append(f"| {label} | {g['n']} | {' | '.join(_fmt(g['values'][k], True) for k in keys)} |")
    lines += _recall_lines(report)
    paper = PAPER.get(report["experiment"], ())
    if paper:
        paper_cols = [column_key(c, d) for c, d in COLUMNS]
        lines += ["", "## The paper's numbers (APRO3D-Net, KITTI val, AP R40 3D) — for reference, not our runs", ""]
        if dataset != "kitti":
            lines += ["These are KITTI numbers: they are not comparable with the synthetic world above.", ""]
        lines += [f"| method (paper) | {_header([{'class': c, 'difficulty': d} for c, d in COLUMNS])} | source |",
                  "|" + "---|" * (len(COLUMNS) + 2)]
        for label, values, source in paper:
            cells = [f"{values[k]:.2f}" if k in values else "–" for k in paper_cols]
            lines.append(f"| {label} | {' | '.join(cells)} | {source} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# PNG

_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127)]


def render_chart(report: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """A grouped bar chart: one group per column, one bar per method (mean), error bars ± std."""
    from PIL import Image, ImageDraw, ImageFont

    cols = report["columns"]
    rows = report["rows"]
    font = ImageFont.load_default()
    n_methods = max(1, len(rows))
    bar_w, gap, left, top, bottom, legend_w = 18, 28, 60, 50, 60, 300
    group_w = max(n_methods * bar_w + gap, 120)
    plot_h = 300
    width = left + max(1, len(cols)) * group_w + legend_w
    height = top + plot_h + bottom
    tops = [c["mean"] + (c["std"] or 0.0) for r in rows for c in r["values"].values() if c["mean"] is not None]
    ymax = min(100.0, max(10.0, 10.0 * math.ceil(max(tops, default=10.0) * 1.05 / 10.0)))
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)

    def y(v: float) -> float:
        return top + plot_h * (1.0 - max(0.0, min(v, ymax)) / ymax)

    step = 10.0 if ymax > 30 else 5.0
    tick = 0.0
    while tick <= ymax + 1e-9:
        draw.line([(left, y(tick)), (left + len(cols) * group_w, y(tick))], fill=(225, 225, 225))
        draw.text((left - 8, y(tick)), f"{tick:g}", fill=(0, 0, 0), font=font, anchor="rm")
        tick += step
    draw.line([(left, top), (left, top + plot_h), (left + len(cols) * group_w, top + plot_h)], fill=(0, 0, 0))
    draw.text((8, 8), f"{report['experiment']} ({report.get('dataset', '?')}): {report['metric']}, "
              f"mean ± std over seeds", fill=(0, 0, 0), font=font)
    for g, col in enumerate(cols):
        x0 = left + g * group_w + (group_w - n_methods * bar_w) / 2
        for m, row in enumerate(rows):
            cell = row["values"][col["key"]]
            if cell["mean"] is None:
                continue
            colour = _PALETTE[m % len(_PALETTE)]
            xa, xb = x0 + m * bar_w, x0 + (m + 1) * bar_w - 3
            draw.rectangle([xa, y(cell["mean"]), xb, y(0.0)], fill=colour)
            if cell["std"] is not None:
                xc = (xa + xb) / 2
                lo, hi = y(cell["mean"] - cell["std"]), y(cell["mean"] + cell["std"])
                draw.line([(xc, lo), (xc, hi)], fill=(0, 0, 0), width=1)
                draw.line([(xc - 4, lo), (xc + 4, lo)], fill=(0, 0, 0))
                draw.line([(xc - 4, hi), (xc + 4, hi)], fill=(0, 0, 0))
        draw.text((x0 + n_methods * bar_w / 2, top + plot_h + 14),
                  f"{col['class']} {col['difficulty']}", fill=(0, 0, 0), font=font, anchor="mt")
    lx = left + len(cols) * group_w + 20
    for m, row in enumerate(rows):
        ly = top + 18 * m
        draw.rectangle([lx, ly, lx + 12, ly + 12], fill=_PALETTE[m % len(_PALETTE)])
        state = f"n={row['n']}" + (", failed" if row["failed"] and row["n"] == 0 else "")
        draw.text((lx + 18, ly), f"{row['label']} ({state})", fill=(0, 0, 0), font=font)
    return atomic_write(path, lambda tmp: image.save(tmp, format="PNG"))


def write_report_files(folder: str | os.PathLike, stem: str, report: Mapping[str, Any],
                       markdown: Callable[[Mapping[str, Any]], str],
                       chart: Callable[[Mapping[str, Any], Path], Path]) -> dict[str, Path]:
    """``STEM.json``, ``STEM.md`` (``markdown(report)``) and ``STEM.png`` (``chart``) in ``folder``, each
    written whole."""
    folder = Path(folder)
    return {
        "json": write_text_atomic(folder / f"{stem}.json", json.dumps(report, indent=2) + "\n"),
        "markdown": write_text_atomic(folder / f"{stem}.md", markdown(report)),
        "png": chart(report, folder / f"{stem}.png"),
    }


def write_report(exp_dir: str | os.PathLike, report: Mapping[str, Any]) -> dict[str, Path]:
    """``report.json``, ``report.md`` and ``report.png`` in ``exp_dir``, each written whole."""
    return write_report_files(exp_dir, "report", report, format_markdown, render_chart)

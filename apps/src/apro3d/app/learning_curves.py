"""``apro3d curves``: learning curves — AP against the training budget, one *finished* schedule per point.

A point of a curve is a whole run: the config's one-cycle schedule sized to ``steps`` optimiser steps
(``train.max_steps``, with enough epochs to reach them), trained from scratch with ``train.seed``, its
BatchNorm statistics re-estimated, scored on the val split with the KITTI metric. It is never an
intermediate checkpoint of a longer run: half-way through a one-cycle schedule the learning rate is
still high and the weights are far from where a schedule of that length would end.

Every run writes under ``OUT/<name>/steps<S>/seed<k>/`` what an ``apro3d ablate`` run writes
(``config.yaml``, ``train_log.jsonl``, ``last.pt``, ``eval/``, ``metrics.json`` or ``error.json``); the
same ``--resume`` rules apply. After every run the report is rewritten: ``OUT/curves.json``,
``curves.md`` (a table per metric: mean ± std over seeds per budget) and ``curves.png`` (AP against
steps, log scale, one panel per class).

A curve is *flat* when the means of its last three budgets lie within ``FLAT_AP`` (1 AP point) of
each other and do not all lie below ``FLAT_AP``; its plateau is then their mean. Three budgets all
under 1 AP are a class the detector has not started to learn (``learning: False``), not a plateau at
zero. A curve with fewer than three scored budgets is not judged. Runs are ordered seed by seed,
budgets ascending, so a whole one-seed curve comes first.
"""

from __future__ import annotations

import math
import os
import shlex
import shutil
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._io import atomic_write
from .ablation import run_action
from .ablation_report import _read_run, cpu_seconds, mean_std, write_report_files

__all__ = ["FLAT_AP", "METRICS", "CurvePlan", "plan_curve_runs", "curve_run_dir", "run_curves",
           "build_curve_report", "format_curves_markdown", "render_curves", "write_curve_report",
           "smallest_budget_reaching", "flat_from"]

#: the last three budgets' means must lie within this many AP points for a curve to be flat
FLAT_AP = 1.0

#: (class, box view) of the curves, moderate difficulty, AP R40
METRICS: tuple[tuple[str, str], ...] = (("Car", "3d"), ("Pedestrian", "3d"), ("Cyclist", "3d"),
                                        ("Car", "bev"), ("Pedestrian", "bev"), ("Cyclist", "bev"))


@dataclass(frozen=True)
class CurvePlan:
    """One point of one curve for one seed; ``action`` as in ``ablation.RunPlan``."""

    name: str
    steps: int
    seed: int
    run_dir: Path
    action: str


def curve_run_dir(out: str | os.PathLike, name: str, steps: int, seed: int) -> Path:
    return Path(out) / name / f"steps{steps}" / f"seed{seed}"


def _check_names(names: Sequence[str]) -> list[str]:
    names = [str(n) for n in names]
    if not names:
        raise ValueError("configs: expected at least one config, got none")
    if len(set(names)) != len(names):
        raise ValueError(f"configs: expected distinct names (file stems), got {names}")
    for n in names:
        if not n or "/" in n or n.startswith("."):
            raise ValueError(f"configs: expected a plain name for each config, got {n!r}")
    return names


def _check_budgets(steps: Sequence[int]) -> list[int]:
    out = []
    for s in steps:
        if isinstance(s, bool) or not isinstance(s, int) or s < 1:
            raise ValueError(f"steps: expected integers >= 1, got {s!r}")
        out.append(int(s))
    if not out:
        raise ValueError("steps: expected at least one budget, got none")
    if len(set(out)) != len(out):
        raise ValueError(f"steps: expected distinct budgets, got {list(steps)}")
    return sorted(out)


def _check_seeds(seeds: Sequence[int]) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: expected at least one seed, got none")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds: expected distinct seeds, got {seeds}")
    return seeds


def plan_curve_runs(names: Sequence[str], steps: Sequence[int], seeds: Sequence[int],
                    out: str | os.PathLike, *, resume: bool) -> list[CurvePlan]:
    """Every (seed, budget, config), seed-major and budgets ascending. Without ``resume`` any earlier
    file of these runs is an error: results are never mixed or overwritten silently."""
    names, steps, seeds = _check_names(names), _check_budgets(steps), _check_seeds(seeds)
    plans = []
    for seed in seeds:
        for s in steps:
            for name in names:
                d = curve_run_dir(out, name, s, seed)
                plans.append(CurvePlan(name, s, seed, d, run_action(d, resume=resume)))
    return plans


def run_curves(
    configs: Mapping[str, str | os.PathLike],
    steps: Sequence[int],
    *,
    seeds: Sequence[int] = (0, 1),
    out: str | os.PathLike = "out/curves",
    resume: bool = False,
    root: str | None = None,
    overrides: Sequence[str] = (),
    bn_batches: int = 24,
    command: str | None = None,
    report_span: tuple[Sequence[int], Sequence[int]] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train and score every (config, budget, seed); return the report (also written to ``out``).

    ``configs``: curve name -> config file. ``bn_batches``: training batches for the BatchNorm
    re-estimation before scoring (24, as ``apro3d demo``, so a curve point and the demo are scored
    alike). ``command``: the command line recorded in the report (default: a reconstruction).
    ``report_span``: the (budgets, seeds) the report covers, when they are more than the ones run
    here (a caller adding seeds at one budget of curves it ran before); default: the ones run."""
    from .ablation import RunPlan, _run_one, _write_json
    from .trainer import TrainingTerminated

    configs = {str(k): Path(v) for k, v in configs.items()}
    names = _check_names(list(configs))
    for name, path in configs.items():
        if not path.is_file():
            raise FileNotFoundError(f"configs: {name}: no such config file {path}")
    steps, seeds = _check_budgets(steps), _check_seeds(seeds)
    if isinstance(bn_batches, bool) or not isinstance(bn_batches, int) or bn_batches < 0:
        raise ValueError(f"bn_batches: expected an integer >= 0, got {bn_batches!r}")
    out = Path(out)
    if command is None:
        command = "apro3d curves " + " ".join(
            [*(shlex.quote(str(p)) for p in configs.values()), "--steps", *map(str, steps),
             "--seeds", *map(str, seeds), "--out", shlex.quote(str(out)),
             *([] if root is None else ["--root", shlex.quote(root)]),
             *(x for o in overrides for x in ("--set", shlex.quote(o))),
             *([] if bn_batches == 24 else ["--bn-batches", str(bn_batches)])])
    plans = plan_curve_runs(names, steps, seeds, out, resume=resume)
    span_steps, span_seeds = steps, seeds
    if report_span is not None:
        span_steps = _check_budgets(sorted(set(report_span[0]) | set(steps)))
        span_seeds = _check_seeds(sorted(set(report_span[1]) | set(seeds)))
    meta = {"command": command, "configs": {k: str(v) for k, v in configs.items()}, "overrides": list(overrides),
            "bn_batches": bn_batches}
    for i, plan in enumerate(plans, 1):
        head = f"[{i}/{len(plans)}] {plan.name}, {plan.steps} steps, seed {plan.seed}"
        if plan.action == "skip":
            log(f"{head}: finished before, skipped")
            continue
        log(f"{head}: {configs[plan.name]}")
        budget = [f"train.max_steps={plan.steps}", "train.max_minutes=null"]
        try:
            if plan.action == "retry":
                shutil.rmtree(plan.run_dir)
            run = RunPlan(plan.name, plan.seed, plan.run_dir, "start" if plan.action == "retry" else plan.action)
            record = _run_one(run, configs[plan.name], experiment="curves", root=root, budget=budget,
                              overrides=overrides, bn_batches=bn_batches, log=log)
            car = record["final"].get("Car", {}).get("3d", {}).get("R40", {}).get("moderate")
            log(f"    done: {record['steps']} steps in {record['train_seconds']:.0f} s"
                + (f", Car moderate 3D AP {car:.2f}" if car is not None else ""))
        except TrainingTerminated:
            write_curve_report(out, build_curve_report(out, names, span_steps, span_seeds, meta))
            raise
        except Exception as exc:  # noqa: BLE001 - a failed run is recorded; the others go on
            _write_json(plan.run_dir / "error.json", {
                "status": "failed", "experiment": "curves", "method": plan.name, "seed": plan.seed,
                "steps": plan.steps, "config": str(configs[plan.name]), "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc()})
            log(f"    FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        write_curve_report(out, build_curve_report(out, names, span_steps, span_seeds, meta))
    report = build_curve_report(out, names, span_steps, span_seeds, meta)
    write_curve_report(out, report)
    return report


# --------------------------------------------------------------------------------------------------
# the report


def _ap(stage: Mapping[str, Any] | None, cls: str, view: str) -> float | None:
    try:
        value = stage[cls][view]["R40"]["moderate"]
    except (KeyError, TypeError):
        return None
    return None if value is None else float(value)


def metric_key(cls: str, view: str) -> str:
    return f"{cls}/{view}"


def _flat(points: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Flatness of a curve from its points (ascending budgets); only budgets with a mean count."""
    scored = [p for p in points if p["mean"] is not None]
    if len(scored) < 3:
        return {"flat": None, "plateau": None, "spread": None, "judged_on": [p["steps"] for p in scored]}
    last = scored[-3:]
    means = [p["mean"] for p in last]
    spread = max(means) - min(means)
    learning = max(means) >= FLAT_AP
    flat = learning and spread <= FLAT_AP + 1e-9
    return {"flat": flat, "plateau": math.fsum(means) / 3 if flat else None, "spread": spread,
            "learning": learning, "judged_on": [p["steps"] for p in last]}


def build_curve_report(out: str | os.PathLike, names: Sequence[str], steps: Sequence[int], seeds: Sequence[int],
                       meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The curves from the run folders under ``out``: per config, stage (``final``, and ``first_stage``
    for two-stage models) and metric, one point per budget (mean ± std over the scored seeds)."""
    out = Path(out)
    names, steps, seeds = _check_names(names), _check_budgets(steps), _check_seeds(seeds)
    curves = []
    for name in names:
        runs = {(s, k): _read_run(curve_run_dir(out, name, s, k)) for s in steps for k in seeds}
        stages = ["final"] + (["first_stage"] if any(r.get("first_stage") for r in runs.values()
                                                     if r["status"] == "ok") else [])
        entry: dict[str, Any] = {"name": name, "stages": {}, "runs": []}
        for (s, k), r in sorted(runs.items()):
            entry["runs"].append({"steps": s, "seed": k, "status": r["status"],
                                  "train_seconds": r.get("train_seconds"), "trained_steps": r.get("steps"),
                                  "error": r.get("error") if r["status"] == "failed" else None})
        for stage in stages:
            per_metric = {}
            for cls, view in METRICS:
                points = []
                for s in steps:
                    vals = {k: _ap(r.get(stage), cls, view) for (b, k), r in runs.items()
                            if b == s and r["status"] == "ok"}
                    vals = {k: v for k, v in vals.items() if v is not None}
                    mean, std = mean_std(list(vals.values()))
                    points.append({"steps": s, "mean": mean, "std": std, "n": len(vals),
                                   "per_seed": {str(k): v for k, v in sorted(vals.items())}})
                per_metric[metric_key(cls, view)] = {"points": points, **_flat(points)}
            entry["stages"][stage] = per_metric
        entry["cpu_hours"] = math.fsum(cpu_seconds(r) for r in runs.values() if r["status"] == "ok") / 3600.0
        curves.append(entry)
    return {"kind": "learning_curves", "metric": "AP R40, moderate, val split (%)", "flat_ap": FLAT_AP,
            "steps": steps, "seeds": seeds, "metrics": [metric_key(c, v) for c, v in METRICS],
            **dict(meta or {}), "curves": curves}


def flat_from(points: Sequence[Mapping[str, Any]]) -> int | None:
    """The smallest budget from which a curve stays flat: the points scored at it and at every larger
    budget (three at least) lie within ``FLAT_AP`` of each other, and not all below ``FLAT_AP``. None
    when no such budget exists (the curve is not flat at its end, not learning, or too short). A
    curve that was flat in the middle and rose again is flat only from where it stops moving."""
    scored = [p for p in sorted(points, key=lambda p: p["steps"]) if p["mean"] is not None]
    best = None
    for i in range(len(scored) - 3, -1, -1):  # grow the tail backwards while it stays within FLAT_AP
        means = [p["mean"] for p in scored[i:]]
        if max(means) - min(means) > FLAT_AP + 1e-9:
            break
        if max(means) >= FLAT_AP:
            best = scored[i]["steps"]
    return best


def smallest_budget_reaching(report: Mapping[str, Any], name: str, fraction: float = 0.9,
                             metric: str = "Car/3d", stage: str = "final") -> int | None:
    """The smallest budget of curve ``name`` whose mean reaches ``fraction`` of its plateau (None
    while the curve is not flat)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction: expected a number in (0, 1], got {fraction!r}")
    for c in report["curves"]:
        if c["name"] == name:
            curve = c["stages"][stage][metric]
            if not curve["flat"]:
                return None
            for p in curve["points"]:
                if p["mean"] is not None and p["mean"] >= fraction * curve["plateau"]:
                    return p["steps"]
            return None
    raise ValueError(f"name: expected one of {[c['name'] for c in report['curves']]}, got {name!r}")


def _fmt(p: Mapping[str, Any]) -> str:
    if p["mean"] is None:
        return "–"
    text = f"{p['mean']:.2f}"
    if p["std"] is not None:
        text += f" ± {p['std']:.2f}"
    return text + f" ({p['n']})"


def _verdict(curve: Mapping[str, Any]) -> str:
    if curve["flat"] is None:
        return "not judged (< 3 budgets scored)"
    if curve["flat"]:
        return f"flat (spread {curve['spread']:.2f}), plateau {curve['plateau']:.2f}"
    if not curve.get("learning", True):
        return f"**not learning** (last three all below {FLAT_AP:g} AP)"
    return f"**not flat** (last three spread {curve['spread']:.2f})"


def format_curves_markdown(report: Mapping[str, Any]) -> str:
    steps = report["steps"]
    lines = ["# Learning curves", "",
             f"{report['metric']}: mean ± sample std over the seeds scored (n), for schedules of each length "
             f"(every point a whole one-cycle schedule trained from scratch, BatchNorm re-estimated on "
             f"{report.get('bn_batches', '?')} training batches). Seeds: "
             f"{', '.join(map(str, report['seeds']))}. Flat: the last three budgets' means within "
             f"{report['flat_ap']:g} AP.", ""]
    if report.get("command"):
        lines += ["Made with:", "", f"    {report['command']}", ""]
    for c in report["curves"]:
        cfg = report.get("configs", {}).get(c["name"], "")
        lines += [f"## {c['name']}" + (f" (`{cfg}`)" if cfg else ""), "",
                  f"Training CPU time of the scored runs: {c['cpu_hours']:.2f} h (each run's training time "
                  f"times its torch threads).", ""]
        for stage, per_metric in c["stages"].items():
            title = "full model" if stage == "final" else "its RPN alone (first stage of the same runs)"
            lines += [f"{title}:", "", "| metric | " + " | ".join(f"{s} steps" for s in steps) + " | curve |",
                      "|---|" + "---:|" * len(steps) + "---|"]
            for key, curve in per_metric.items():
                cls, view = key.split("/")
                lines.append(f"| {cls} {view.upper()} mod. | " + " | ".join(_fmt(p) for p in curve["points"])
                             + f" | {_verdict(curve)} |")
            lines.append("")
        failed = [r for r in c["runs"] if r["status"] == "failed"]
        pending = [r for r in c["runs"] if r["status"] == "pending"]
        if failed:
            lines += ["Failed: " + "; ".join(f"{r['steps']} steps seed {r['seed']}: {r['error']}" for r in failed), ""]
        if pending:
            lines += ["Not run yet: " + ", ".join(f"{r['steps']} steps seed {r['seed']}" for r in pending), ""]
    return "\n".join(lines)


_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def render_curves(report: Mapping[str, Any], path: str | os.PathLike, view: str = "3d") -> Path:
    """One panel per class (moderate, ``view`` boxes): AP against steps on a log axis, one line per
    curve (full model solid, its RPN alone thin), ± std as vertical bars."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default()
    classes = [c for c, v in METRICS if v == view]
    pw, ph, left, top, bottom, gap = 300, 240, 50, 40, 50, 30
    legend_h = 16 * (2 * len(report["curves"]) + 1)
    width = left + len(classes) * (pw + gap)
    height = top + ph + bottom + legend_h
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    steps = report["steps"]
    lo, hi = math.log10(min(steps)), math.log10(max(steps))
    span = hi - lo if hi > lo else 1.0
    draw.text((8, 8), f"learning curves: AP R40 {view.upper()} moderate (val) against training steps; "
              "mean ± std over seeds", fill=(0, 0, 0), font=font)
    for i, cls in enumerate(classes):
        x0 = left + i * (pw + gap)

        def x(s: float, x0: float = x0) -> float:
            return x0 + 10 + (pw - 20) * ((math.log10(s) - lo) / span if hi > lo else 0.5)

        def y(v: float) -> float:
            return top + ph * (1.0 - max(0.0, min(v, 100.0)) / 100.0)

        for t in range(0, 101, 20):
            draw.line([(x0, y(t)), (x0 + pw, y(t))], fill=(228, 228, 228))
            if i == 0:
                draw.text((x0 - 6, y(t)), str(t), fill=(0, 0, 0), font=font, anchor="rm")
        draw.rectangle([x0, top, x0 + pw, top + ph], outline=(0, 0, 0))
        for s in steps:
            draw.text((x(s), top + ph + 6), str(s), fill=(0, 0, 0), font=font, anchor="mt")
        draw.text((x0 + pw / 2, top + ph + 24), f"{cls}: steps (log)", fill=(0, 0, 0), font=font, anchor="mt")
        for j, c in enumerate(report["curves"]):
            colour = _PALETTE[j % len(_PALETTE)]
            for stage, width_px in (("final", 2), ("first_stage", 1)):
                if stage not in c["stages"]:
                    continue
                pts = [p for p in c["stages"][stage][metric_key(cls, view)]["points"] if p["mean"] is not None]
                xy = [(x(p["steps"]), y(p["mean"])) for p in pts]
                if len(xy) > 1:
                    draw.line(xy, fill=colour, width=width_px)
                for p, (px, py) in zip(pts, xy, strict=True):
                    r = 3 if stage == "final" else 2
                    draw.ellipse([px - r, py - r, px + r, py + r], fill=colour)
                    if p["std"] is not None:
                        draw.line([(px, y(p["mean"] - p["std"])), (px, y(p["mean"] + p["std"]))], fill=colour)
    ly = top + ph + bottom
    for j, c in enumerate(report["curves"]):
        colour = _PALETTE[j % len(_PALETTE)]
        draw.line([(left, ly + 6), (left + 20, ly + 6)], fill=colour, width=2)
        draw.text((left + 26, ly), f"{c['name']} (full model)", fill=(0, 0, 0), font=font)
        ly += 16
        if "first_stage" in c["stages"]:
            draw.line([(left, ly + 6), (left + 20, ly + 6)], fill=colour, width=1)
            draw.text((left + 26, ly), f"{c['name']}: its RPN alone", fill=(0, 0, 0), font=font)
            ly += 16
    return atomic_write(path, lambda tmp: image.save(tmp, format="PNG"))


def write_curve_report(out: str | os.PathLike, report: Mapping[str, Any]) -> dict[str, Path]:
    """``curves.json``, ``curves.md`` and ``curves.png`` in ``out``, each written whole."""
    return write_report_files(out, "curves", report, format_curves_markdown, render_curves)

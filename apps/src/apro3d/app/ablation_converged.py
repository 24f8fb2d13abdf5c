"""``apro3d ablate --protocol converged``: every row of an experiment trained for the same number of
steps (so epochs: the rows share their world and batch size), chosen from the rows' own learning
curves so that the slowest row's curve is flat.

1. **Curves.** Every row's config is trained at each of ``curve_steps`` with each of ``curve_seeds``
   (``apro3d curves`` runs, under ``OUT/<experiment>/curves/``).
2. **The budget.** Per row, the smallest budget from which its curve of ``metric`` (Car 3D moderate
   of the full model by default) stays within ``FLAT_AP`` (``learning_curves.flat_from``); the
   protocol's budget is the largest of these: the slowest row's. A row whose curve is not flat by the
   end of the curves makes the budget the largest curve budget, and that row is marked **not flat**
   in the table instead of being averaged in as if it had converged.
3. **The table.** Every row is run at that budget with every seed of ``seeds``: the curve points at
   that budget are those very runs (same config, seed and schedule), so only the missing seeds train.
   The ablation report (``OUT/<experiment>/report.{md,json,png}``) is built from them, with the
   protocol in its header: steps, epochs, seeds, the slowest row, CPU-hours per row.

Everything resumes like the other runners: finished runs are skipped, interrupted ones continue from
``last.pt``, and the reports are rewritten after every run.
"""

from __future__ import annotations

import os
import shlex
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .ablation import _experiment, grid
from .learning_curves import FLAT_AP, _check_budgets, _check_seeds, _verdict, curve_run_dir, flat_from

__all__ = ["PROTOCOLS", "choose_budget", "run_converged"]

PROTOCOLS = ("fixed", "converged")


def choose_budget(curve_report: Mapping[str, Any], rows: Sequence[str], metric: str = "Car/3d",
                  stage: str = "final") -> dict[str, Any]:
    """The converged protocol's budget from a learning-curve report (``build_curve_report``) holding
    a curve per row: ``{"steps", "slowest", "rows": {row: {"flat_from", "flat", "verdict"}}}``.
    ``steps`` is the largest ``flat_from`` over the rows, or the report's largest budget when some row
    is not flat by then (``flat`` False for it); ``slowest`` names the row that set it."""
    curves = {c["name"]: c for c in curve_report["curves"]}
    missing = [r for r in rows if r not in curves]
    if missing:
        raise ValueError(f"curves: expected a curve for every row {list(rows)}, got none for {missing}")
    out_rows, onsets = {}, {}
    for r in rows:
        try:
            curve = curves[r]["stages"][stage][metric]
        except KeyError as exc:
            raise ValueError(f"metric: the curve of {r!r} has no {stage}/{metric} (missing {exc})") from None
        onset = flat_from(curve["points"])
        if onset is not None:
            onsets[r] = onset
        out_rows[r] = {"flat_from": onset, "verdict": _verdict(curve)}
    last = max(curve_report["steps"])
    if len(onsets) == len(rows):
        steps = max(onsets.values())
        slowest = max(rows, key=lambda r: (onsets[r], -list(rows).index(r)))
    else:
        steps, slowest = last, next(r for r in rows if r not in onsets)
    for entry in out_rows.values():
        entry["flat"] = entry["flat_from"] is not None and entry["flat_from"] <= steps
    return {"steps": int(steps), "slowest": slowest, "metric": metric, "stage": stage, "flat_ap": FLAT_AP,
            "rows": out_rows}


def run_converged(
    experiment: str,
    *,
    curve_steps: Sequence[int],
    curve_seeds: Sequence[int] = (0, 1),
    seeds: Sequence[int] = (0, 1, 2),
    dataset: str = "synthetic",
    root: str | None = None,
    out: str | os.PathLike = "out/ablation",
    resume: bool = False,
    overrides: Sequence[str] = (),
    bn_batches: int = 16,
    metric: str = "Car/3d",
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Curves, budget, table (see the module's docstring); returns the ablation report, which carries
    the protocol (``report["protocol"]``). The curves and the table share ``bn_batches``."""
    from .ablation_report import build_report, write_report
    from .learning_curves import build_curve_report, run_curves

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ValueError("--protocol converged: runs in one process (its curves are not distributed); "
                         "start it without torchrun")
    exp = _experiment(experiment)
    configs = grid(exp.name, dataset)
    rows = [m.key for m in exp.methods]
    curve_steps, curve_seeds, seeds = _check_budgets(curve_steps), _check_seeds(curve_seeds), _check_seeds(seeds)
    if len(curve_steps) < 3:
        raise ValueError(f"curve_steps: expected at least three budgets (flatness is judged on three), "
                         f"got {curve_steps}")
    out = Path(out)
    exp_dir, curves_dir = out / exp.name, out / exp.name / "curves"
    sets = [x for o in overrides for x in ("--set", shlex.quote(o))]
    command = " ".join(["apro3d ablate", exp.name, "--protocol converged", "--dataset", dataset,
                        "--curve-steps", *map(str, curve_steps), "--curve-seeds", *map(str, curve_seeds),
                        "--seeds", *map(str, seeds), "--out", shlex.quote(str(out)),
                        *([] if root is None else ["--root", shlex.quote(root)]), *sets,
                        "--bn-batches", str(bn_batches)])
    log(f"{exp.name}, converged protocol: curves of {len(rows)} rows at {curve_steps} steps, "
        f"seeds {curve_seeds} -> {curves_dir}")
    curves = run_curves(configs, curve_steps, seeds=curve_seeds, out=curves_dir, resume=resume, root=root,
                        overrides=overrides, bn_batches=bn_batches, command=command, log=log)
    choice = choose_budget(curves, rows, metric)
    budget = choice["steps"]
    log(f"budget: {budget} steps (slowest row {choice['slowest']!r}); rows not flat by then: "
        f"{[r for r, e in choice['rows'].items() if not e['flat']] or 'none'}")
    extra = sorted(set(seeds) - set(curve_seeds))
    if extra:  # the runs of the curves at this budget are the table's; only the other seeds train
        curves = run_curves(configs, [budget], seeds=extra, out=curves_dir, resume=True, root=root,
                            overrides=overrides, bn_batches=bn_batches, command=command,
                            report_span=(curve_steps, curve_seeds), log=log)
    else:
        curves = build_curve_report(curves_dir, rows, curve_steps, curve_seeds, {"command": command})
    protocol = {
        "name": "converged", **choice, "curve_steps": curve_steps, "curve_seeds": curve_seeds,
        "curves": str(Path("curves") / "curves.md"),
        "curves_cpu_hours": sum(c["cpu_hours"] for c in curves["curves"]),
    }
    meta = {"dataset": dataset, "seeds": seeds, "budget": f"{budget} steps (converged protocol)",
            "overrides": list(overrides), "bn_batches": bn_batches, "command": command, "protocol": protocol}
    report = build_report(exp, exp_dir, seeds, meta,
                          run_path=lambda key, s: curve_run_dir(curves_dir, key, budget, s))
    write_report(exp_dir, report)
    return report

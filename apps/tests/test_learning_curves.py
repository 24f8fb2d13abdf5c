"""``apro3d curves``: run planning, the report's statistics and flatness against hand computations,
and one real end-to-end run whose step budget exceeds the config's epochs (the schedule must finish)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from apro3d.app.learning_curves import (
    FLAT_AP,
    build_curve_report,
    curve_run_dir,
    format_curves_markdown,
    plan_curve_runs,
    smallest_budget_reaching,
    write_curve_report,
)

REPO = Path(__file__).resolve().parents[2]


def _metrics(car3d: float, ped3d: float = 10.0, first: float | None = None) -> dict:
    def stage(car):
        return {"Car": {"3d": {"R40": {"moderate": car}}, "bev": {"R40": {"moderate": car + 5.0}}},
                "Pedestrian": {"3d": {"R40": {"moderate": ped3d}}, "bev": {"R40": {"moderate": ped3d}}},
                "Cyclist": {"3d": {"R40": {"moderate": 0.0}}, "bev": {"R40": {"moderate": 0.0}}}}
    return {"status": "ok", "steps": 1, "train_seconds": 1800.0, "final": stage(car3d),
            "first_stage": None if first is None else stage(first)}


def _write(out: Path, name: str, steps: int, seed: int, record: dict) -> None:
    d = curve_run_dir(out, name, steps, seed)
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps(record))


def test_plan_is_seed_major_budgets_ascending_and_refuses_old_runs_without_resume(tmp_path):
    plans = plan_curve_runs(["a", "b"], [40, 10], [1, 0], tmp_path, resume=False)
    assert [(p.seed, p.steps, p.name) for p in plans] == [
        (1, 10, "a"), (1, 10, "b"), (1, 40, "a"), (1, 40, "b"),
        (0, 10, "a"), (0, 10, "b"), (0, 40, "a"), (0, 40, "b")]
    assert {p.action for p in plans} == {"start"}
    _write(tmp_path, "a", 10, 1, _metrics(1.0))
    (curve_run_dir(tmp_path, "b", 10, 1)).mkdir(parents=True)
    (curve_run_dir(tmp_path, "b", 10, 1) / "last.pt").write_bytes(b"x")
    (curve_run_dir(tmp_path, "a", 40, 1)).mkdir(parents=True)
    (curve_run_dir(tmp_path, "a", 40, 1) / "error.json").write_text("{}")
    with pytest.raises(ValueError, match="--out: .*already holds a run; pass --resume"):
        plan_curve_runs(["a", "b"], [10, 40], [1, 0], tmp_path, resume=False)
    actions = {(p.name, p.steps, p.seed): p.action
               for p in plan_curve_runs(["a", "b"], [10, 40], [1, 0], tmp_path, resume=True)}
    assert actions[("a", 10, 1)] == "skip"
    assert actions[("b", 10, 1)] == "continue"
    assert actions[("a", 40, 1)] == "retry"
    assert actions[("b", 40, 0)] == "start"


@pytest.mark.parametrize("bad, match", [
    (dict(steps=[]), "steps: expected at least one budget"),
    (dict(steps=[10, 10]), "steps: expected distinct budgets"),
    (dict(steps=[0]), r"steps: expected integers >= 1, got 0"),
    (dict(steps=[True]), "steps: expected integers >= 1, got True"),
    (dict(seeds=[]), "seeds: expected at least one seed"),
    (dict(seeds=[3, 3]), "seeds: expected distinct seeds"),
    (dict(names=["a", "a"]), "configs: expected distinct names"),
    (dict(names=["../x"]), "configs: expected a plain name"),
])
def test_bad_arguments_are_named(tmp_path, bad, match):
    kw = dict(names=["a"], steps=[10], seeds=[0]) | bad
    with pytest.raises(ValueError, match=match):
        plan_curve_runs(kw["names"], kw["steps"], kw["seeds"], tmp_path, resume=False)


def test_report_means_stds_flatness_and_plateau_against_hand_values(tmp_path):
    # Car 3D of curve "a": budget -> seed -> AP; by hand: means 20, 60, 70.5, 70, 70.9
    car = {10: {0: 18.0, 1: 22.0}, 20: {0: 59.0, 1: 61.0}, 40: {0: 70.0, 1: 71.0},
           80: {0: 70.0, 1: 70.0}, 160: {0: 71.8, 1: 70.0}}
    for steps, per_seed in car.items():
        for seed, ap in per_seed.items():
            _write(tmp_path, "a", steps, seed, _metrics(ap, ped3d=steps / 4, first=ap - 10.0))
    report = build_curve_report(tmp_path, ["a"], list(car), [0, 1], {"command": "apro3d curves x"})
    curve = report["curves"][0]
    pts = curve["stages"]["final"]["Car/3d"]["points"]
    assert [p["mean"] for p in pts] == pytest.approx([20.0, 60.0, 70.5, 70.0, 70.9])
    assert pts[0]["std"] == pytest.approx(math.sqrt(((18 - 20) ** 2 + (22 - 20) ** 2) / 1))  # ddof 1
    assert [p["n"] for p in pts] == [2] * 5
    c3 = curve["stages"]["final"]["Car/3d"]
    # last three means 70.5, 70.0, 70.9: spread 0.9 <= 1 -> flat, plateau their mean
    assert c3["flat"] is True and c3["spread"] == pytest.approx(0.9)
    assert c3["plateau"] == pytest.approx((70.5 + 70.0 + 70.9) / 3)
    assert c3["judged_on"] == [40, 80, 160]
    # Pedestrian grows by steps/4: 10, 20, 40 over the last three -> not flat
    ped = curve["stages"]["final"]["Pedestrian/3d"]
    assert ped["flat"] is False and ped["plateau"] is None and ped["spread"] == pytest.approx(30.0)
    assert c3["learning"] is True and ped["learning"] is True
    # Cyclist is 0.00 at every budget: the same value three times, but a class never learned, not a
    # plateau at zero
    cyc = curve["stages"]["final"]["Cyclist/3d"]
    assert cyc["spread"] == 0.0 and cyc["flat"] is False and cyc["learning"] is False and cyc["plateau"] is None
    assert smallest_budget_reaching(report, "a", 0.9, metric="Cyclist/3d") is None
    # BEV = 3D + 5 in these files; the first stage = final - 10
    assert curve["stages"]["final"]["Car/bev"]["points"][0]["mean"] == pytest.approx(25.0)
    assert curve["stages"]["first_stage"]["Car/3d"]["points"][1]["mean"] == pytest.approx(50.0)
    assert curve["cpu_hours"] == pytest.approx(10 * 1800 / 3600)
    # 90 % of the plateau 70.47 is 63.42: first reached at 40 steps (60 at 20 is below)
    assert smallest_budget_reaching(report, "a", 0.9) == 40
    assert smallest_budget_reaching(report, "a", 0.8) == 20
    assert smallest_budget_reaching(report, "a", 0.9, metric="Pedestrian/3d") is None  # not flat
    with pytest.raises(ValueError, match="name: expected one of"):
        smallest_budget_reaching(report, "b")
    md = format_curves_markdown(report)
    assert "apro3d curves x" in md and "**not flat** (last three spread 30.00)" in md
    assert "**not learning** (last three all below 1 AP)" in md
    assert "| Car 3D mod. | 20.00 ± 2.83 (2) |" in md
    paths = write_curve_report(tmp_path, report)
    assert json.loads(paths["json"].read_text())["curves"][0]["name"] == "a"
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert FLAT_AP == 1.0


def test_pending_and_failed_runs_stay_out_of_the_means(tmp_path):
    _write(tmp_path, "a", 10, 0, _metrics(30.0))
    d = curve_run_dir(tmp_path, "a", 10, 1)
    d.mkdir(parents=True)
    (d / "error.json").write_text(json.dumps({"error": "RuntimeError: boom"}))
    report = build_curve_report(tmp_path, ["a"], [10, 20, 40], [0, 1])
    pts = report["curves"][0]["stages"]["final"]["Car/3d"]["points"]
    assert (pts[0]["mean"], pts[0]["n"], pts[0]["std"]) == (30.0, 1, None)
    assert pts[1]["mean"] is None and pts[1]["n"] == 0
    curve = report["curves"][0]["stages"]["final"]["Car/3d"]
    assert curve["flat"] is None  # fewer than three budgets scored: not judged
    md = format_curves_markdown(report)
    assert "Failed: 10 steps seed 1: RuntimeError: boom" in md
    assert "Not run yet: 20 steps seed 0" in md


@pytest.mark.slow
def test_curves_cli_runs_a_whole_schedule_past_the_configs_epochs(tmp_path, tiny_world):
    """Budget 3 steps, batch 1, 2 training frames, the config's ``train.epochs`` forced to 1 (2 steps):
    the run must still train its 3 steps (epochs extended), score, and write the report."""
    from apro3d.app.cli import main

    root = tiny_world
    out = tmp_path / "curves"
    args = ["curves", str(REPO / "configs/synthetic/second.yaml"), "--steps", "3", "--seeds", "0",
            "--out", str(out), "--root", str(root), "--bn-batches", "1",
            "--set", "train.batch_size=1", "--set", "train.progress=false", "--set", "train.epochs=1"]
    assert main(args) == 0
    record = json.loads((curve_run_dir(out, "second", 3, 0) / "metrics.json").read_text())
    assert record["steps"] == 3
    log = [json.loads(x) for x in (curve_run_dir(out, "second", 3, 0) / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "step" in r][-1] == 3
    report = json.loads((out / "curves.json").read_text())
    assert report["command"].startswith("apro3d curves ") and "--steps 3" in report["command"]
    assert report["curves"][0]["stages"]["final"]["Car/3d"]["points"][0]["n"] == 1
    # a second call without --resume refuses; with it, everything is skipped and the report rewritten
    assert main(args) == 2
    assert main([*args, "--resume"]) == 0

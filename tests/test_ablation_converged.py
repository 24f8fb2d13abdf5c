"""``apro3d ablate --protocol converged``: the flat-from rule and the budget against hand-made curves,
and the whole orchestration (curves, budget, the table's extra seeds only, the report's protocol and
marks) with a stand-in trainer whose AP is a known function of (row, steps)."""

from __future__ import annotations

import json

import pytest

from apro3d.app import ablation
from apro3d.app.ablation_converged import choose_budget, run_converged
from apro3d.app.ablation_report import cpu_seconds
from apro3d.app.learning_curves import curve_run_dir, flat_from


def _points(values: dict[int, float | None]) -> list[dict]:
    return [{"steps": s, "mean": v} for s, v in values.items()]


@pytest.mark.parametrize("values, expected", [
    ({100: 10.0, 200: 50.0, 400: 60.0, 800: 60.5, 1600: 60.8}, 400),  # 60.0..60.8: flat from 400
    ({100: 10.0, 200: 59.9, 400: 60.0, 800: 60.5, 1600: 60.8}, 200),  # the whole tail within 0.9
    ({100: 10.0, 200: 50.0, 400: 60.0, 800: 61.5}, None),  # 60 -> 61.5: the last three spread 11.5
    ({100: 10.0, 200: 60.0, 400: 60.5, 800: 70.0, 1600: 70.2, 3200: 70.4}, 800),  # flat in the middle, rose again
    ({100: 0.1, 200: 0.2, 400: 0.0}, None),  # all below 1 AP: not learning
    ({100: 50.0, 200: 50.1}, None),  # two points: too short to judge
    ({100: 40.0, 200: None, 400: 60.0, 800: 60.2, 1600: 60.1}, 400),  # unscored budgets do not count
    ({1600: 60.8, 100: 10.0, 800: 60.5, 400: 60.0, 200: 50.0}, 400),  # order of the points does not matter
])
def test_flat_from_against_hand_readings(values, expected):
    assert flat_from(_points(values)) == expected


def _curve_report(curves: dict[str, dict[int, float | None]]) -> dict:
    steps = sorted({s for v in curves.values() for s in v})
    return {"steps": steps, "curves": [
        {"name": n, "stages": {"final": {"Car/3d": {"points": _points(v), "flat": None, "spread": None}}}}
        for n, v in curves.items()]}


def test_budget_is_the_slowest_rows_onset_and_an_unflat_row_takes_the_last_budget():
    both = _curve_report({"a": {100: 10.0, 200: 50.0, 400: 60.0, 800: 60.5, 1600: 60.8},
                          "b": {100: 5.0, 200: 30.0, 400: 50.0, 800: 55.0, 1600: 55.5, 3200: 55.9}})
    got = choose_budget(both, ["a", "b"])
    assert (got["steps"], got["slowest"]) == (800, "b")
    assert got["rows"]["a"]["flat_from"] == 400 and got["rows"]["b"]["flat_from"] == 800
    assert got["rows"]["a"]["flat"] and got["rows"]["b"]["flat"]

    unflat = _curve_report({"a": {100: 10.0, 200: 59.9, 400: 60.0, 800: 60.5},
                            "b": {100: 5.0, 200: 30.0, 400: 50.0, 800: 55.0}})
    got = choose_budget(unflat, ["a", "b"])
    assert (got["steps"], got["slowest"]) == (800, "b")
    assert got["rows"]["a"]["flat"] and not got["rows"]["b"]["flat"] and got["rows"]["b"]["flat_from"] is None

    with pytest.raises(ValueError, match=r"curves: expected a curve for every row .* none for \['c'\]"):
        choose_budget(both, ["a", "b", "c"])


def test_cpu_seconds_is_elapsed_times_threads_with_the_old_records_fallback():
    assert cpu_seconds({"train_elapsed_seconds": 1800.0, "threads": 2, "train_seconds": 100.0}) == 3600.0
    assert cpu_seconds({"train_seconds": 100.0}) == 100.0


# Car moderate 3D of the stand-in trainer per (row, steps); the seed adds 0.1 * seed
FLAT = {"vector": {100: 10.0, 200: 59.9, 400: 60.0, 800: 60.5, 1600: 60.8},  # flat from 200
        "multihead": {100: 5.0, 200: 30.0, 400: 54.8, 800: 55.0, 1600: 55.5}}  # flat from 400


def _record(car: float, steps: int, seed: int) -> dict:
    def stage(c):
        return {"Car": {d: {"R40": {"easy": c + 5, "moderate": c, "hard": c - 5}} for d in ("3d", "bev")},
                "Pedestrian": {d: {"R40": {"moderate": 20.0}} for d in ("3d", "bev")},
                "Cyclist": {d: {"R40": {"moderate": 30.0}} for d in ("3d", "bev")}}
    return {"status": "ok", "seed": seed, "steps": steps, "epochs": steps // 50,
            "train_seconds": 900.0, "train_elapsed_seconds": 1800.0, "threads": 2,
            "final": stage(car), "first_stage": stage(car - 3.0),
            "recall": {"thresholds": [0.3, 0.5, 0.7],
                       "final": {"all": {"0.3": 0.9, "0.5": 0.8, "0.7": 0.5 + 0.01 * seed}},
                       "proposals": {"all": {"0.3": 0.95, "0.5": 0.9, "0.7": None}}}}


class StandIn:
    """Replaces ``ablation._run_one``: records (row, steps, seed) and writes the run's metrics."""

    def __init__(self, car):
        self.car, self.calls = car, []

    def __call__(self, plan, config, *, budget, **kw):
        steps = int(next(b for b in budget if b.startswith("train.max_steps=")).split("=")[1])
        self.calls.append((plan.method, steps, plan.seed))
        record = _record(self.car[plan.method][steps] + 0.1 * plan.seed, steps, plan.seed)
        plan.run_dir.mkdir(parents=True, exist_ok=True)
        (plan.run_dir / "metrics.json").write_text(json.dumps(record))
        return record


BUDGETS = [100, 200, 400, 800, 1600]


def test_converged_protocol_runs_curves_then_only_the_missing_seeds_at_the_budget(tmp_path, monkeypatch):
    stand_in = StandIn(FLAT)
    monkeypatch.setattr(ablation, "_run_one", stand_in)
    rep = run_converged("attention", curve_steps=BUDGETS, curve_seeds=[0, 1], seeds=[0, 1, 2], out=tmp_path,
                        log=lambda *_: None)
    curve_calls = [(m, s, k) for k in (0, 1) for s in BUDGETS for m in ("vector", "multihead")]
    assert stand_in.calls == curve_calls + [("vector", 400, 2), ("multihead", 400, 2)]
    p = rep["protocol"]
    assert (p["steps"], p["slowest"]) == (400, "multihead")
    assert (p["rows"]["vector"]["flat_from"], p["rows"]["multihead"]["flat_from"]) == (200, 400)
    vector, multihead = rep["rows"]
    assert vector["n"] == multihead["n"] == 3
    # the table's cells are the runs at 400 steps: mean of AP + 0.1 k over k = 0, 1, 2
    assert vector["values"]["Car/moderate"]["mean"] == pytest.approx(60.1)
    assert multihead["values"]["Car/moderate"]["mean"] == pytest.approx(54.9)
    assert vector["cpu_hours"] == pytest.approx(3.0)  # 3 runs x 1800 s x 2 threads
    assert p["curves_cpu_hours"] == pytest.approx(2 * (5 * 2 + 1) * 1.0)  # every curve point, seed 2 included
    gain = next(g for g in rep["gains"] if g["minuend"] == "vector" and g["subtrahend"] == "multihead")
    assert gain["values"]["Car/moderate"]["mean"] == pytest.approx(5.2) and gain["n"] == 3
    md = (tmp_path / "attention" / "report.md").read_text()
    assert "Protocol **converged**: every row trained **400 steps** (8 epochs)" in md
    assert "the slowest row, multi-head attention, is flat from there" in md
    assert "not flat" not in md and "Not converged" not in md
    assert "--protocol converged" in md
    # recall in percent over the three seeds at the budget; a rate no run scored stays empty
    assert "| vector attention (paper) | 3 | 95.00 ± 0.00 | 90.00 ± 0.00 | – | 90.00 ± 0.00 | 80.00 ± 0.00 | " \
           "51.00 ± 1.00 |" in md
    curves = json.loads((tmp_path / "attention" / "curves" / "curves.json").read_text())
    assert curves["steps"] == BUDGETS and curves["seeds"] == [0, 1, 2]
    assert (curve_run_dir(tmp_path / "attention" / "curves", "vector", 400, 2) / "metrics.json").is_file()

    # a second call without --resume refuses; with it, nothing trains again
    with pytest.raises(ValueError, match="--resume"):
        run_converged("attention", curve_steps=BUDGETS, seeds=[0, 1, 2], out=tmp_path, log=lambda *_: None)
    stand_in.calls.clear()
    again = run_converged("attention", curve_steps=BUDGETS, seeds=[0, 1, 2], out=tmp_path, resume=True,
                          log=lambda *_: None)
    assert stand_in.calls == [] and again["protocol"]["steps"] == 400


def test_a_row_not_flat_by_the_last_budget_is_marked_not_averaged_in_silently(tmp_path, monkeypatch):
    rising = {**FLAT, "multihead": {100: 5.0, 200: 30.0, 400: 50.0, 800: 53.0, 1600: 56.0}}
    monkeypatch.setattr(ablation, "_run_one", StandIn(rising))
    rep = run_converged("attention", curve_steps=BUDGETS, curve_seeds=[0], seeds=[0], out=tmp_path,
                        log=lambda *_: None)
    assert rep["protocol"]["steps"] == 1600 and not rep["protocol"]["rows"]["multihead"]["flat"]
    assert rep["protocol"]["rows"]["vector"]["flat"]
    md = (tmp_path / "attention" / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| multi-head attention |"))
    assert "curve at 1600 steps: **not flat** (last three spread 6.00)" in row
    assert "| vector vs multi-head (**a row not flat**) | 1 |" in md
    assert "| vector attention (paper) vs its RPN alone | 1 |" in md
    assert "**Not converged**: multi-head attention" in md
    assert "multi-head attention is not flat by the curves' largest budget" in md


@pytest.mark.parametrize("extra, match", [
    ([], "expected --curve-steps"),
    (["--curve-steps", "100", "200", "400", "--epochs", "3"], "drop --epochs"),
    (["--curve-steps", "100", "200"], "at least three budgets"),
])
def test_converged_cli_names_its_bad_arguments(tmp_path, capsys, extra, match):
    from apro3d.app.cli import main

    assert main(["ablate", "attention", "--protocol", "converged", "--out", str(tmp_path), *extra]) == 2
    assert match in capsys.readouterr().err


def test_curve_arguments_need_the_converged_protocol(tmp_path, capsys):
    from apro3d.app.cli import main

    assert main(["ablate", "attention", "--curve-steps", "100", "200", "400", "--out", str(tmp_path)]) == 2
    assert "only with --protocol converged" in capsys.readouterr().err

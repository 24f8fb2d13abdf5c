"""`apro3d ablate` without training: the config grids, the report's maths against hand computations,
failed runs in the table, the resume plan, the PNG."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from apro3d.app import ablation
from apro3d.app.ablation import EXPERIMENTS, Experiment, Gain, Method, grid, plan_runs, run_experiment
from apro3d.app.ablation_report import build_report, format_markdown, mean_std, render_chart, write_report
from apro3d.app.config import to_dict

ROOT = Path(__file__).resolve().parents[1]
ABLATION = ROOT / "configs" / "ablation"


def _flat(data, prefix=""):
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def _under(key: str, axes) -> bool:
    return any(key == a or key.startswith(a + ".") for a in axes)


# --------------------------------------------------------------------------------------------------
# grids


def test_every_experiment_has_one_file_per_method_and_nothing_else():
    for dataset in ablation.DATASETS:
        for name, exp in EXPERIMENTS.items():
            folder = ABLATION / dataset / name
            assert sorted(p.stem for p in folder.glob("*.yaml")) == sorted(m.key for m in exp.methods)
            assert list(grid(name, dataset).values()) == [folder / f"{m.key}.yaml" for m in exp.methods]
            for path in folder.glob("*.yaml"):
                assert path.read_text().lstrip().startswith("#"), f"{path}: say what the row is"
                assert "_base_: ../recipes/" in path.read_text()


@pytest.mark.parametrize("dataset", ablation.DATASETS)
@pytest.mark.parametrize("experiment", list(EXPERIMENTS))
def test_grid_configs_load_and_differ_only_on_their_axis(experiment, dataset):
    """Every config resolves strictly (as the runner resolves it: budget and seed applied) and two
    siblings differ on the experiment's axes and nowhere else. For rpn-swap the Part-A2 and PointRCNN
    rows need those architectures' configs (configs/<dataset>/parta2*.yaml, pointrcnn*.yaml)."""
    exp = EXPERIMENTS[experiment]
    flat = {}
    for key, path in grid(experiment, dataset).items():
        cfg = ablation._resolve(path, root="/somewhere", budget=ablation.budget_overrides(epochs=3),
                                overrides=(), seed=4)
        assert cfg.train.seed == 4 and cfg.train.epochs == 3 and cfg.data.root == "/somewhere"
        flat[key] = _flat(to_dict(cfg))
    keys = list(flat)
    # rpn-swap: each detector keeps its own recipe's optimiser, batch and GT-sampling mode (on KITTI the
    # official configs differ: swh_kitti.yaml samples on top of the scene, kitti_dataset.yaml tops up);
    # everything else in data, the epochs and the seed are the same for every row
    rpn_swap_axes = ("optim", "train.batch_size", "data.augment.gt_sampling", "data.augment.gt_limit_whole_scene")
    axes = (*exp.axes, *rpn_swap_axes) if experiment == "rpn-swap" else exp.axes
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            differ = {k for k in set(flat[a]) | set(flat[b]) if flat[a].get(k) != flat[b].get(k)}
            assert differ, f"{a} and {b} are the same config"
            outside = sorted(k for k in differ if not _under(k, axes))
            assert not outside, f"{experiment}/{a} vs {b} differ outside {axes}: {outside}"
            assert any(_under(k, exp.axes) for k in differ)


def test_rfe_axes_take_the_documented_values():
    def refiner(exp, key, dataset="synthetic"):
        return ablation._resolve(grid(exp, dataset)[key], root=None, budget=[], overrides=(), seed=0).model.refiner

    assert [refiner("position-encoding", k).position_encoding for k in
            ("none", "center", "center_and_vertices", "vertices")] == ["none", "center", "center_and_vertices",
                                                                       "vertices"]
    assert [refiner("attention", k).attention for k in ("vector", "multihead")] == ["vector", "multihead"]
    for dataset, reps in (("synthetic", 2), ("kitti", 3)):  # the recipe's own repetition count
        pools = [refiner("pooling", k, dataset) for k in ("all_at_once", "sequential_once", "sequential_repeated")]
        assert [(p.scheme, p.repetitions) for p in pools[1:]] == [("sequential", 1), ("sequential", reps)]
        assert pools[0].scheme == "all_at_once"


def test_synthetic_recipe_uses_a_dedicated_larger_world():
    cfg = ablation._resolve(grid("attention")["vector"], root=None, budget=[], overrides=(), seed=0)
    assert cfg.data.root == "data/synthetic_ablation"
    assert cfg.data.synthetic.frames == 200 and cfg.data.synthetic.val_frames == 40


def test_budget_overrides():
    assert ablation.budget_overrides(epochs=5) == ["train.epochs=5", "train.max_steps=null", "train.max_minutes=null"]
    assert ablation.budget_overrides(budget_minutes=2.5) == ["train.max_minutes=2.5"]
    assert ablation.budget_overrides() == []
    for bad in ({"epochs": 0}, {"budget_minutes": -1.0}, {"epochs": 2, "budget_minutes": 1.0}):
        with pytest.raises(ValueError):
            ablation.budget_overrides(**bad)


# --------------------------------------------------------------------------------------------------
# report maths


_TOY = Experiment("toy", "a toy grid", ("model.refiner.attention",),
                  (Method("a", "A"), Method("b", "B"), Method("c", "C")),
                  (Gain("A vs B", "a", "b"), Gain("A vs its RPN alone", "a"), Gain("C vs A", "c", "a")))


def _metrics(car: tuple[float, float, float], cyc: float, ped: float) -> dict:
    def cls(e, m, h):
        return {"3d": {"R40": {"easy": e, "moderate": m, "hard": h}, "R11": {"easy": 0, "moderate": 0, "hard": 0}}}

    return {"Car": cls(*car), "Cyclist": cls(0.0, cyc, 0.0), "Pedestrian": cls(0.0, ped, 0.0)}


def _ok(path: Path, final: dict, first: dict | None = None) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.json").write_text(json.dumps({"status": "ok", "final": final, "first_stage": first,
                                                    "first_stage_error": None}))


def _failed(path: Path, error: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "error.json").write_text(json.dumps({"status": "failed", "error": error, "traceback": "..."}))


@pytest.fixture()
def toy_runs(tmp_path) -> Path:
    d = tmp_path / "toy"
    # A: Car moderate 50, 52, 57 over seeds 0, 1, 2; its RPN alone 45, 50, 51
    for s, (m, rpn) in enumerate([(50.0, 45.0), (52.0, 50.0), (57.0, 51.0)]):
        _ok(d / "a" / f"seed{s}", _metrics((80.0 + s, m, 40.0), 30.0 + s, 20.0),
            _metrics((70.0, rpn, 35.0), 25.0, 15.0))
    # B: seed 2 failed; Car moderate 40, 45
    _ok(d / "b" / "seed0", _metrics((70.0, 40.0, 30.0), 20.0, 10.0))
    _ok(d / "b" / "seed1", _metrics((71.0, 45.0, 31.0), 22.0, 12.0))
    _failed(d / "b" / "seed2", "RuntimeError: out of memory | on the GPU\nsecond line")
    # C: every seed failed
    for s in range(3):
        _failed(d / "c" / f"seed{s}", "ImportError: no module apro3d.voxel_backbones.pointrcnn")
    return d


def test_mean_and_sample_std_by_hand():
    assert mean_std([]) == (None, None)
    assert mean_std([3.0]) == (3.0, None)
    m, s = mean_std([50.0, 52.0, 57.0])
    assert m == pytest.approx(53.0) and s == pytest.approx(math.sqrt((9 + 1 + 16) / 2))
    assert s == pytest.approx(np.std([50.0, 52.0, 57.0], ddof=1))


def test_report_rows_gains_and_failures_by_hand(toy_runs):
    rep = build_report(_TOY, toy_runs, [0, 1, 2], {"dataset": "synthetic", "budget": "2 epochs"})
    assert [c["key"] for c in rep["columns"]] == ["Car/easy", "Car/moderate", "Car/hard", "Cyclist/moderate",
                                                 "Pedestrian/moderate"]
    a, b, c = rep["rows"]
    assert a["n"] == 3 and a["values"]["Car/moderate"]["mean"] == pytest.approx(53.0)
    assert a["values"]["Car/moderate"]["std"] == pytest.approx(math.sqrt(13.0))
    assert a["values"]["Car/easy"]["mean"] == pytest.approx(81.0)
    assert a["values"]["Car/easy"]["std"] == pytest.approx(1.0)
    assert a["first_stage"]["Car/moderate"]["mean"] == pytest.approx((45 + 50 + 51) / 3)
    assert b["n"] == 2 and b["values"]["Car/moderate"]["mean"] == pytest.approx(42.5)
    assert b["values"]["Car/moderate"]["std"] == pytest.approx(math.sqrt(2 * 2.5**2))
    assert b["failed"] == [{"seed": 2, "error": "RuntimeError: out of memory | on the GPU\nsecond line"}]
    assert c["n"] == 0 and len(c["failed"]) == 3 and c["values"]["Car/moderate"]["mean"] is None
    ab, a_rpn, ca = rep["gains"]
    # paired over seeds 0, 1 (B's seed 2 failed): 50 - 40 = 10, 52 - 45 = 7
    assert ab["n"] == 2 and ab["seeds"] == [0, 1]
    assert ab["values"]["Car/moderate"]["mean"] == pytest.approx(8.5)
    assert ab["values"]["Car/moderate"]["std"] == pytest.approx(math.sqrt(2 * 1.5**2))
    assert ab["values"]["Car/moderate"]["per_seed"] == {"0": 10.0, "1": 7.0}
    # vs its RPN alone: 5, 2, 6
    assert a_rpn["n"] == 3 and a_rpn["values"]["Car/moderate"]["mean"] == pytest.approx(13 / 3)
    assert a_rpn["values"]["Car/moderate"]["std"] == pytest.approx(np.std([5.0, 2.0, 6.0], ddof=1))
    assert ca["n"] == 0 and ca["values"]["Car/moderate"]["mean"] is None
    json.dumps(rep)  # JSON-able as it is


def test_markdown_shows_numbers_failures_and_the_papers_separately(toy_runs):
    rep = build_report(_TOY, toy_runs, [0, 1, 2], {"dataset": "synthetic", "budget": "2 epochs"})
    md = format_markdown(rep)
    lines = md.splitlines()
    row_a = next(line for line in lines if line.startswith("| A | 3 |"))
    assert "81.00 ± 1.00 | 53.00 ± 3.61 | 40.00 ± 0.00 | 31.00 ± 1.00 | 20.00 ± 0.00" in row_a
    row_b = next(line for line in lines if line.startswith("| B | 2 |"))
    assert "42.50 ± 3.54" in row_b and "**failed** (seed 2): RuntimeError: out of memory \\| on the GPU" in row_b
    assert "second line" not in md
    row_c = next(line for line in lines if line.startswith("| C | 0 |"))
    assert row_c.count("failed") >= 5 and "ImportError" in row_c
    gain = next(line for line in lines if line.startswith("| A vs B | 2 |"))
    assert "+8.50 ± 2.12" in gain
    assert "Protocol: a fixed budget per run; convergence not checked" in md  # no curve behind it
    # toy has no paper numbers; a real experiment prints them in their own, labelled table
    assert "paper" not in md.lower()
    pe = EXPERIMENTS["position-encoding"]
    md_pe = format_markdown(build_report(pe, toy_runs, [0], {"dataset": "synthetic"}))
    paper_part = md_pe.split("## The paper's numbers")[1]
    assert "84.85" in paper_part and "84.85" not in md_pe.split("## The paper's numbers")[0]
    assert "not comparable with the synthetic world" in paper_part


def test_single_seed_cells_have_no_spread_and_missing_classes_drop_columns(tmp_path):
    exp = Experiment("one", "one", ("x",), (Method("a", "A"),), ())
    _ok(tmp_path / "a" / "seed0", {"Car": {"3d": {"R40": {"easy": 1.0, "moderate": 2.0, "hard": 3.0}}}})
    rep = build_report(exp, tmp_path, [0, 1])
    assert [c["key"] for c in rep["columns"]] == ["Car/easy", "Car/moderate", "Car/hard"]
    assert rep["rows"][0]["values"]["Car/moderate"] == {"mean": 2.0, "std": None, "n": 1, "per_seed": {"0": 2.0}}
    assert rep["rows"][0]["pending"] == [1]
    line = next(line for line in format_markdown(rep).splitlines() if line.startswith("| A |"))
    assert "| 1.00 | 2.00 | 3.00 |" in line and "±" not in line and "not run yet (seed 1)" in line


def test_png_and_files_are_written_whole(toy_runs, tmp_path):
    from PIL import Image

    rep = build_report(_TOY, toy_runs, [0, 1, 2], {"dataset": "synthetic"})
    paths = write_report(tmp_path / "out", rep)
    assert json.loads(paths["json"].read_text())["rows"][0]["n"] == 3
    assert paths["markdown"].read_text() == format_markdown(rep)
    with Image.open(paths["png"]) as im:
        assert im.format == "PNG" and im.size[0] > 400 and im.size[1] > 300
        pixels = np.asarray(im.convert("RGB"))
    # A's bars are drawn in the first palette colour, B's in the second; C has none (all failed)
    assert (pixels == (31, 119, 180)).all(-1).sum() > 500
    assert (pixels == (255, 127, 14)).all(-1).sum() > 300
    assert not list((tmp_path / "out").glob(".*.tmp"))
    # an all-failed report still draws (no bars)
    empty = build_report(_TOY, tmp_path / "nothing", [0], {})
    assert render_chart(empty, tmp_path / "empty.png").is_file()


# --------------------------------------------------------------------------------------------------
# runner without training (the run itself is replaced; the end-to-end tests train for real)


def test_plan_refuses_to_mix_results_without_resume(tmp_path):
    assert {p.action for p in plan_runs("attention", tmp_path, [0, 1], resume=False)} == {"start"}
    _ok(tmp_path / "attention" / "vector" / "seed0", {})
    _failed(tmp_path / "attention" / "vector" / "seed1", "boom")
    (tmp_path / "attention" / "multihead" / "seed0").mkdir(parents=True)
    (tmp_path / "attention" / "multihead" / "seed0" / "last.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="--resume"):
        plan_runs("attention", tmp_path, [0, 1], resume=False)
    plans = plan_runs("attention", tmp_path, [0, 1], resume=True)
    assert [(p.method, p.seed, p.action) for p in plans] == [
        ("vector", 0, "skip"), ("multihead", 0, "continue"), ("vector", 1, "retry"), ("multihead", 1, "start")]
    with pytest.raises(ValueError, match="distinct"):
        plan_runs("attention", tmp_path, [0, 0], resume=True)


def test_a_failed_run_is_recorded_and_the_others_go_on(tmp_path, monkeypatch):
    calls = []

    def fake_run(plan, config, **kw):
        calls.append((plan.method, plan.seed, plan.action))
        if plan.method == "multihead" and plan.seed == 1:
            raise RuntimeError("CUDA error: an illegal memory access")
        _ok(plan.run_dir, _metrics((90.0, 80.0 + plan.seed, 70.0), 50.0, 40.0),
            _metrics((85.0, 75.0, 65.0), 45.0, 35.0))
        return {}

    monkeypatch.setattr(ablation, "_run_one", fake_run)
    rep = run_experiment("attention", seeds=[0, 1], out=tmp_path, log=lambda *_: None)
    assert calls == [("vector", 0, "start"), ("multihead", 0, "start"), ("vector", 1, "start"),
                     ("multihead", 1, "start")]
    err = json.loads((tmp_path / "attention" / "multihead" / "seed1" / "error.json").read_text())
    assert err["error"] == "RuntimeError: CUDA error: an illegal memory access" and "Traceback" in err["traceback"]
    vector, multihead = rep["rows"]
    assert vector["n"] == 2 and multihead["n"] == 1 and multihead["failed"][0]["seed"] == 1
    assert "**failed** (seed 1): RuntimeError: CUDA error" in (tmp_path / "attention" / "report.md").read_text()
    assert (tmp_path / "attention" / "report.png").is_file()

    # resume: finished runs are skipped, the failed one retried from a clean folder
    calls.clear()
    (tmp_path / "attention" / "multihead" / "seed1" / "stale.txt").write_text("x")
    monkeypatch.setattr(ablation, "_run_one", lambda plan, config, **kw: (calls.append(
        (plan.method, plan.seed, plan.action, sorted(p.name for p in plan.run_dir.glob("*")))),
        _ok(plan.run_dir, _metrics((1.0, 2.0, 3.0), 4.0, 5.0)))[0])
    rep = run_experiment("attention", seeds=[0, 1], out=tmp_path, resume=True, log=lambda *_: None)
    assert calls == [("multihead", 1, "retry", [])]
    assert rep["rows"][1]["n"] == 2 and not rep["rows"][1]["failed"]

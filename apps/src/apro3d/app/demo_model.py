"""The demo's committed model: SECOND + RFE trained far longer than a 12-minute demo can, shipped with
the repository so that ``apro3d demo`` can show what the same config reaches (issue 16, item 3).

``apps/models/synthetic_apro3d/`` holds

- ``model.pt``: the weights only (no optimiser state), an apro3d checkpoint that
  ``Detector.from_checkpoint`` reads, with the config it was trained with;
- ``config.yaml``, ``train_log.jsonl``, ``metrics.json``: the run's own files (``metrics.json``: its
  score on the val split it was trained beside, after BatchNorm re-estimation);
- ``provenance.json``: the command that made it, the commit it was trained at, steps, seed and
  training time.

``make demo-model`` re-makes it: one ``apro3d curves`` point (``apro3d train``'s trainer on the demo's
96 training frames, then the same BatchNorm re-estimation and scoring as every curve point), exported
here by ``python -m apro3d.app.demo_model RUN_DIR``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from ._io import atomic_write, write_text_atomic
from .checkpoint import save_checkpoint
from .config import save_yaml

__all__ = ["MODEL_DIR", "MAX_MODEL_BYTES", "BUDGET_KEYS", "find_demo_model", "export_demo_model",
           "config_differences", "read_provenance"]

#: where the committed model lives, relative to the repository root
MODEL_DIR = Path("apps") / "models" / "synthetic_apro3d"
#: the issue's bound on the committed weights
MAX_MODEL_BYTES = 20 * 1024 * 1024
#: config keys a long run may set differently from the shipped config: its length and where its data
#: lies (the world's 96 training frames are the same for any val split size, see ``curves``)
BUDGET_KEYS = frozenset({
    "train.epochs", "train.max_steps", "train.max_minutes", "train.progress", "train.log_every",
    "data.root", "data.synthetic.frames", "data.synthetic.val_frames",
})


def find_demo_model(start: str | os.PathLike | None = None) -> Path | None:
    """The committed model's folder in the source tree this package runs from (or the cwd's), or None
    (an installed package without the repository)."""
    here = Path(__file__).resolve()
    bases = [Path(start)] if start is not None else [Path.cwd(), *here.parents]
    for base in bases:
        candidate = base / MODEL_DIR
        if (candidate / "model.pt").is_file():
            return candidate
    return None


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def config_differences(trained: dict, shipped: dict, allowed: frozenset[str] = BUDGET_KEYS,
                       names: tuple[str, str] = ("trained", "shipped")) -> list[str]:
    """Keys (dotted) whose values differ between two config dicts, apart from ``allowed``; each entry
    reads ``key: trained=... shipped=...`` (``names`` label the two sides). Lists / tuples compare by
    value."""
    a, b = _flatten(trained), _flatten(shipped)
    out = []
    for key in sorted(set(a) | set(b)):
        if key in allowed:
            continue
        va, vb = a.get(key, "<absent>"), b.get(key, "<absent>")
        if isinstance(va, tuple):
            va = list(va)
        if isinstance(vb, tuple):
            vb = list(vb)
        if va != vb:
            out.append(f"{key}: {names[0]}={va!r} {names[1]}={vb!r}")
    return out


def _git_commit(repo: Path) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def _log_summary(log: Path) -> dict[str, Any]:
    last = None
    with open(log) as f:
        for line in f:
            if line.strip():
                last = json.loads(line)
    if last is None:
        raise ValueError(f"{log}: empty training log")
    return {"steps": int(last["step"]), "train_seconds": float(last["time"]) if "time" in last else None}


def export_demo_model(run_dir: str | os.PathLike, dest: str | os.PathLike, *, command: str,
                      commit: str | None = None, machine: str | None = None,
                      data_root: str | None = None) -> dict[str, Any]:
    """Write the model of the finished run ``run_dir`` (``last.pt``, ``config.yaml``, ``train_log.jsonl``,
    optionally ``metrics.json``) to ``dest`` as the committed demo model; returns the provenance.

    ``command``: what made the run; ``commit``: the commit it was trained at (default: this
    repository's HEAD); ``data_root``: the data folder to record in the exported config instead of the
    run's own (a run made in a work folder of one machine records that machine's path). The exported
    ``config.yaml`` is the checkpoint's config. Refuses a run whose checkpoint has no config, weights
    that do not fit it, or weights over ``MAX_MODEL_BYTES``."""
    import dataclasses

    from .detector import Detector

    run_dir, dest = Path(run_dir), Path(dest)
    for name in ("last.pt", "config.yaml", "train_log.jsonl"):
        if not (run_dir / name).is_file():
            raise ValueError(f"run_dir: expected a finished training run holding {name}, found none in {run_dir}")
    detector = Detector.from_checkpoint(run_dir / "last.pt")  # refuses weights that do not fit their config
    if data_root is not None:
        detector.config = dataclasses.replace(detector.config,
                                              data=dataclasses.replace(detector.config.data, root=str(data_root)))
    summary = _log_summary(run_dir / "train_log.jsonl")
    if commit is None:
        commit = _git_commit(Path(__file__).resolve().parents[4])
    dest.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dest / "model.pt", detector.state())
    size = (dest / "model.pt").stat().st_size
    if size > MAX_MODEL_BYTES:
        (dest / "model.pt").unlink()
        raise ValueError(f"model.pt: expected at most {MAX_MODEL_BYTES} bytes of weights, got {size}")
    save_yaml(detector.config, dest / "config.yaml")
    for name in ("train_log.jsonl", "metrics.json"):
        if (run_dir / name).is_file():
            atomic_write(dest / name, lambda tmp, src=run_dir / name: shutil.copyfile(src, tmp))
    provenance = {
        "command": command,
        "commit": commit,
        "architecture": detector.architecture,
        "seed": int(detector.config.train.seed),
        "steps": summary["steps"],
        "train_seconds": summary["train_seconds"],
        "machine": machine,
        "model_bytes": size,
    }
    write_text_atomic(dest / "provenance.json", json.dumps(provenance, indent=2) + "\n")
    return provenance


def read_provenance(model_dir: str | os.PathLike) -> dict[str, Any]:
    return json.loads((Path(model_dir) / "provenance.json").read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m apro3d.app.demo_model", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="a finished run (last.pt, config.yaml, train_log.jsonl)")
    ap.add_argument("--dest", default=str(MODEL_DIR), help=f"default: {MODEL_DIR}")
    ap.add_argument("--command", required=True, help="the command that made the run (recorded)")
    ap.add_argument("--commit", default=None, help="the commit it was trained at (default: HEAD)")
    ap.add_argument("--machine", default=None, help="what it was trained on (recorded)")
    ap.add_argument("--data-root", default=None, help="the data folder to record in the config (default: the run's)")
    args = ap.parse_args(argv)
    try:
        p = export_demo_model(args.run_dir, args.dest, command=args.command, commit=args.commit,
                              machine=args.machine, data_root=args.data_root)
    except ValueError as exc:
        print(f"apro3d: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.dest}/model.pt ({p['model_bytes'] / 1e6:.1f} MB, {p['steps']} steps, commit {p['commit']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""One stage over several recipe runs (`mixline report stages`): each run's training of that stage
and its final 256-episode evaluation, read from the run's step results and report.json, as one
JSON file per stage (docs/results/stage-<stage>-seeds.json)."""
from __future__ import annotations

import json
from pathlib import Path

from mixline.config import ConfigError

STAGES = ("grasp_lift", "insert", "stir")


def stage_rows(stage: str, run_dirs: list) -> list[dict]:
    if stage not in STAGES:
        raise ConfigError(f"unknown stage {stage!r} (stages: {list(STAGES)})")
    k = STAGES.index(stage) + 1
    rows = []
    for d in map(Path, run_dirs):
        train, final = d / "steps" / f"{k}_train_{stage}.json", d / "steps" / f"{k}_eval_{stage}.json"
        report = d / "report.json"
        if not (train.is_file() and final.is_file() and report.is_file()):
            raise ConfigError(f"{d}: not a finished mixline run (needs steps/{train.name}, steps/{final.name} "
                              "and report.json)")
        t, e, rep = (json.loads(p.read_text()) for p in (train, final, report))
        if t.get("given"):
            raise ConfigError(f"{d}: stage {stage} was given ({t['given']}), not trained by the run")
        rows.append({"run_dir": str(d), "seed": rep["stages"][stage]["seed"], "success": e["success_rate"],
                     "success_ci95": e["success_ci95"], "eval_episodes": e["episodes"], "eval_seed": e["seed"],
                     "eval_failures": e.get("failures"), "heldout_best": t.get("heldout_best"),
                     "selected_iteration": t.get("selected_iteration"), "stop": t.get("stop"),
                     "iterations": t.get("iterations"), "env_steps": t.get("env_steps"),
                     "wall_clock_s": t.get("wall_clock_s"), "retries": t.get("retries", 0),
                     "train_success_rolling": t.get("rolling_success"), "warm_start": t.get("warm_start"),
                     "start_bank": _bank(d, k, stage),
                     "preset": rep.get("preset"), "provenance": rep.get("provenance")})
    return rows


def _bank(run_dir: Path, k: int, stage: str) -> dict | None:
    """Where stage k's training starts came from (stages 2 and 3): the previous stage's policy, or
    the scripted expert as a fallback."""
    path = run_dir / "steps" / f"{k - 1}_bank_for_{stage}.json"
    if k == 1 or not path.is_file():
        return None
    b = json.loads(path.read_text())
    return {"source": b.get("source"), "policy_rows": b.get("policy_rows"),
            "policy_success_rate": b.get("policy_success_rate")}


def write_stage_seeds(stage: str, run_dirs: list, path, command: str) -> dict:
    from mixline.data.atomic import atomic_write_text
    from mixline.train.provenance import current
    rows = stage_rows(stage, run_dirs)
    out = {"stage": f"coffee/{stage}", "command": command, "written_by": current(), "runs": rows,
           "seeds": len(rows), "at_least_0.9": sum(r["success"] >= 0.9 for r in rows)}
    atomic_write_text(Path(path), json.dumps(out, indent=1) + "\n")
    return out

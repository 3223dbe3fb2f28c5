"""Held-out evaluations of training runs, read from their history.jsonl, as one JSON: for each run
its iterations, env steps and training time at each held-out evaluation, the held-out success, and
the reward terms logged then (e.g. to show a stage that never succeeded and what it did instead).

    python tools/heldout_history.py RUN_DIR... --json OUT.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--json", required=True, type=Path)
    args = ap.parse_args()
    out = {}
    for d in args.runs:
        rows = [json.loads(line) for line in (d / "history.jsonl").read_text().splitlines() if line.strip()]
        cfg = json.loads((d / "config.json").read_text())
        out[str(d)] = {"task": cfg["task"], "seed": cfg["run"]["seed"], "evaluations": [
            {"iteration": r["iteration"], "env_steps": r["env_steps"], "elapsed_s": round(r["elapsed_s"], 1),
             "heldout_success": r["eval/success"], "train_success_rolling": r.get("rollout/success_rolling"),
             "reward_terms": {k.split("/", 1)[1]: round(v, 4) for k, v in r.items() if k.startswith("reward/")}}
            for r in rows if "eval/success" in r]}
    args.json.write_text(json.dumps(out, indent=1) + "\n")
    print(f"{len(out)} runs -> {args.json}")


if __name__ == "__main__":
    main()

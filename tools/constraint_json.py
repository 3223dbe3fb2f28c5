"""A CQL+PPO training run's constraint as one JSON: the command, config, provenance, constraint_summary
(gap, bound fraction, alpha' course) and the per-iteration course.

    python tools/constraint_json.py RUN_DIR OUT.json "the mixline train command that made RUN_DIR"
"""
import json
import sys
from pathlib import Path

from mixline.data.atomic import atomic_write_text
from mixline.report.ablation import constraint_summary
from mixline.report.curves import read_history

run, out, command = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
hist = read_history(run)
keys = ("iteration", "env_steps", "cql/gap", "cql/alpha_prime", "cql/bound_fraction", "rollout/success_rolling")
d = {"command": command, "config": json.loads((run / "config.json").read_text()),
     "provenance": json.loads((run / "provenance.json").read_text()) if (run / "provenance.json").exists() else None,
     "constraint": constraint_summary(run),
     "course": [{k: r[k] for k in keys if k in r} for r in hist]}
atomic_write_text(out, json.dumps(d, indent=1) + "\n")
print(out, d["constraint"]["bound_fraction"], len(d["course"]))

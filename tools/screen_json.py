"""An offline screen's JSON from its run folder: the command, config, provenance, evaluation (eval.json,
written by `mixline eval RUN --json`) and the diagnostic rows of its history.

    python tools/screen_json.py RUN_DIR OUT.json "the mixline offline and eval commands"
"""
import json
import sys
from pathlib import Path

from mixline.data.atomic import atomic_write_text
from mixline.report.curves import read_history

run, out, command = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
keys = ("cql/gap", "cql/alpha_prime", "sac/alpha", "q/data_mean", "q/target_mean", "sac/entropy", "iql/v_mean",
        "iql/advantage_mean", "iql/weight_mean", "iql/weight_max", "iql/weight_clipped", "awr/advantage_mean",
        "awr/weight_mean", "awr/weight_max", "awr/weight_clipped")
hist = read_history(run)
diag = [{"update": r["update"], **{k: v for k, v in r.items() if k in keys or k.startswith("diag/")}}
        for r in hist if any(k.startswith("diag/") for k in r)]
d = {"command": command, "config": json.loads((run / "config.json").read_text()),
     "provenance": json.loads((run / "provenance.json").read_text()),
     "eval": json.loads((run / "eval.json").read_text()), "diagnostics": diag}
atomic_write_text(out, json.dumps(d, indent=1) + "\n")
print(out, d["eval"]["successes"], d["eval"]["success_rate"], len(diag))

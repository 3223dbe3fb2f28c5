"""benchmarks/thread_scaling.py runs end to end and reports every scheduler (smoke size)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "thread_scaling.py"


@pytest.mark.timeout(300)
def test_thread_scaling_reports_all_schedulers():
    out = subprocess.run([sys.executable, str(SCRIPT), "--num-envs", "4", "--threads", "2", "--rounds", "2",
                          "--slice", "0.05", "--json"], capture_output=True, text=True, timeout=280)
    assert out.returncode == 0, out.stderr[-2000:]
    d = json.loads(out.stdout)
    schedulers = {"1 thread", "WorldPool", "free threads", "processes"}
    assert set(d["world_steps_per_s"]) == schedulers
    assert all(v > 0 for v in d["world_steps_per_s"].values())
    assert d["speedup_per_round_median"]["1 thread"] == 1.0


def test_thread_scaling_refuses_threads_that_do_not_divide_the_worlds():
    out = subprocess.run([sys.executable, str(SCRIPT), "--num-envs", "5", "--threads", "2"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--threads (2) must divide --num-envs (5)" in out.stderr

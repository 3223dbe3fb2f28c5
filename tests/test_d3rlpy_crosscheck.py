"""benchmarks/d3rlpy_crosscheck.py: its glue to our env (a learner's `predict` drives whole-task
episodes) and its one-line refusal where d3rlpy is missing (d3rlpy itself is an optional extra)."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "d3rlpy_crosscheck.py"


def load_script():
    spec = importlib.util.spec_from_file_location("d3rlpy_crosscheck", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class StillLearner:
    """A stand-in for a d3rlpy learner: zero actions, counting the observations it was asked about."""

    def __init__(self):
        self.calls, self.shapes = 0, set()

    def predict(self, obs):
        self.calls += 1
        self.shapes.add(obs.shape)
        return np.zeros((obs.shape[0], 18), dtype=np.float32)


def test_a_learners_predict_drives_whole_task_episodes_on_the_datasets_env():
    mod = load_script()
    learner = StillLearner()
    result = mod.evaluate(learner, {"task": "coffee/full", "env_config": {"num_threads": 1}}, episodes=2, seed=5)
    assert result["episodes"] == 2 and result["successes"] == 0  # holding still solves nothing
    assert learner.shapes == {(2, 74)} and learner.calls > 10


def test_without_d3rlpy_it_says_so_in_one_line(tmp_path):
    if importlib.util.find_spec("d3rlpy") is not None:
        pytest.skip("d3rlpy is installed here")
    out = subprocess.run([sys.executable, str(SCRIPT), "--dataset", str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "d3rlpy_crosscheck: d3rlpy is not installed here (make d3rlpy; run with .venv-d3rlpy/bin/python)"]


def test_interleaved_rates_compare_each_of_our_windows_with_the_two_of_theirs_around_it():
    """theirs, ours, theirs, ...: a slow hour that halves both libraries in one window does not move
    the ratio; the reported ratio is the median of the per-window ratios."""
    mod = load_script()
    theirs = iter([40.0, 40.0, 20.0, 20.0])  # the VM slows down after the second window
    ours = iter([100.0, 60.0, 30.0])
    r = mod.interleaved_rates(lambda: next(theirs), lambda: next(ours), rounds=3)
    assert r["d3rlpy_updates_per_s"] == [40.0, 40.0, 20.0, 20.0]
    assert r["ratio_windows"] == [2.5, 2.0, 1.5]
    assert r["ours_over_d3rlpy"] == 2.0 and r["ours_updates_per_s"] == 60.0

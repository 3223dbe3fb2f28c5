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

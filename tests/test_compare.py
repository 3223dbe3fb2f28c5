"""`mixline compare` at smoke size: every (algorithm, seed) learned and evaluated on the same
episodes, the JSON and table, a finished run kept on a second call, bad input refused."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mixline.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "expert"
    assert main(["collect", "--source", "expert", "--episodes", "2", "--num-envs", "2", "--seed", "1", "--out",
                 str(out), "--set", "env.episode_length=30", "--threads", "1", "--quiet"]) == 0
    return out


def test_compare_learns_every_algorithm_and_seed_and_reports(dataset, tmp_path, capsys):
    args = ["compare", f"short={dataset}", "--algos", "bc,iql,iql_hot=iql", "--algo-set", "iql_hot:cql.beta=10",
            "--seeds", "2", "--set", "run.updates=20", "--set", "run.log_every=10", "--set", "cql.batch_size=16",
            "--episodes", "2", "--out", str(tmp_path / "c"), "--json", str(tmp_path / "c.json"), "--quiet"]
    assert main(args) == 0
    assert "| short | 0.0% | iql_hot | 2 |" in capsys.readouterr().out
    d = json.loads((tmp_path / "c.json").read_text())["datasets"]["short"]
    assert d["data_success"] == 0.0 and d["data_episodes"] == 2
    assert [(r["algo"], r["seed"]) for r in d["runs"]] == [(a, s) for a in ("bc", "iql", "iql_hot") for s in (0, 1)]
    assert all(r["updates"] == 20 and 0 <= r["success"] <= 1 for r in d["runs"])
    assert set(d["summary"]) == {"bc", "iql", "iql_hot"} and d["test"]["imitation"] == "bc"
    hot = json.loads((tmp_path / "c" / "short" / "iql_hot" / "s0" / "eval.json").read_text())
    assert hot["offline"]["algo"] == "iql" and hot["episodes"] == 2
    mtime = (tmp_path / "c" / "short" / "bc" / "s0" / "eval.json").stat().st_mtime
    assert main(args) == 0  # finished runs are kept
    assert (tmp_path / "c" / "short" / "bc" / "s0" / "eval.json").stat().st_mtime == mtime


@pytest.mark.parametrize("extra,needle", [(["--algos", "ppo"], "ALGO or NAME=ALGO"),
                                          (["--algo-set", "nope:cql.beta=1"], "--algo-set NAME:KEY=VALUE"),
                                          (["--seeds", "0"], "--seeds")])
def test_compare_refuses_bad_input(dataset, tmp_path, extra, needle, capsys):
    assert main(["compare", str(dataset), "--out", str(tmp_path), *extra]) == 2
    assert needle in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "missing")]) == 2
    assert "not a dataset folder" in capsys.readouterr().err


def test_compare_jobs_learn_the_same_runs_in_worker_processes(dataset, tmp_path, capsys):
    """--jobs 2 learns the runs two at a time in spawned workers; at one torch thread per run the
    learned policies are the same as one after another in this process, so is every figure."""
    def args(out, *extra):
        return ["compare", f"short={dataset}", "--algos", "bc,iql", "--seeds", "2", "--set", "run.updates=20",
                "--set", "run.log_every=10", "--set", "cql.batch_size=16", "--set", "run.threads=1",
                "--episodes", "2", "--out", str(tmp_path / out), "--json", str(tmp_path / f"{out}.json"),
                "--quiet", *extra]

    assert main(args("serial")) == 0
    assert main(args("jobs", "--jobs", "2")) == 0
    serial, jobs = (json.loads((tmp_path / f"{o}.json").read_text())["datasets"]["short"] for o in ("serial", "jobs"))
    assert [(r["algo"], r["seed"]) for r in jobs["runs"]] == [(a, s) for a in ("bc", "iql") for s in (0, 1)]
    for a, b in zip(serial["runs"], jobs["runs"]):
        assert a["success"] == b["success"] and a["updates"] == b["updates"] == 20
        last_a, last_b = (json.loads((Path(r["run_dir"]) / "eval.json").read_text())["offline"]["last"] for r in (a, b))
        losses = {k: v for k, v in last_a.items() if k.startswith("loss/")}
        assert losses and losses == {k: last_b[k] for k in losses}  # the same learning, bit for bit
    seed0, seed1 = (json.loads((Path(r["run_dir"]) / "eval.json").read_text())["offline"]["last"]["loss/actor"]
                    for r in serial["runs"][:2])
    assert seed0 != seed1  # the equality above is not trivial: another seed learns otherwise
    assert main(args("jobs", "--jobs", "0")) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err


def test_a_signal_to_compare_jobs_saves_the_runs_in_progress_and_starts_no_more(dataset, tmp_path):
    """SIGTERM to `compare --jobs 2` reaches its two runs: each saves a checkpoint and ends with it;
    the queued third run never starts, and the command says how to continue."""
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "mixline", "compare", f"short={dataset}", "--algos", "bc", "--seeds", "3",
           "--set", "run.updates=10000000", "--set", "run.checkpoint_every=10000000", "--set", "cql.batch_size=16",
           "--set", "run.threads=1", "--episodes", "2", "--out", str(out), "--jobs", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    run_dirs = [out / "short" / "bc" / f"s{s}" for s in range(3)]
    try:
        deadline = time.monotonic() + 180
        while not all((d / "config.json").is_file() for d in run_dirs[:2]):  # both runs are learning
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.2)
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()  # a no-op once it has ended
    assert proc.returncode == 2 and "stopped by a signal" in err and "run the same command again" in err
    for d in run_dirs[:2]:
        assert (d / "checkpoints" / "latest.pt").is_file()  # saved at the signal, not periodically
    assert not run_dirs[2].exists()

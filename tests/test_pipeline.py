"""`mixline run --preset smoke`: the whole recipe end to end, every artifact, and resuming."""
from __future__ import annotations

import json

import pytest
import torch

from mixline.cli import main

pytestmark = pytest.mark.timeout(600)


def test_smoke_run_produces_every_artifact_and_resumes(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    algos = ["--set", "offline_algos=[iql,cql_bc,bc]"]  # the default is iql and bc
    assert main(["run", "--preset", "smoke", "--out", str(out), "--seed", "3", "--with-baseline", *algos]) == 0
    first = capsys.readouterr()
    steps = json.loads(first.out.strip().splitlines()[-1])["steps"]
    expected = {"1_train_grasp_lift", "1_eval_grasp_lift", "1_bank_for_insert", "1_heldout_bank_for_insert",
                "2_train_insert", "2_eval_insert", "2_bank_for_stir", "2_heldout_bank_for_stir", "3_train_stir",
                "3_eval_stir", "4_collect", "5_offline_iql", "5_offline_cql_bc", "5_offline_bc", "6_train_ppo_full",
                "7_eval_iql", "7_eval_cql_bc", "7_eval_bc", "7_eval_ppo_full", "7_eval_chain", "8_video"}
    assert set(steps) == expected
    # one seed drives every step, each derived from it and recorded
    rep = json.loads((out / "report.json").read_text())
    assert rep["seeds"] == {"train": 3, "bank": 503, "heldout_bank": 603, "expert_bank": 703, "collect": 4,
                            "offline": 3, "stage_eval": 803, "eval": 1003}
    assert json.loads((out / "train" / "grasp_lift" / "config.json").read_text())["run"]["seed"] == 3
    assert json.loads((out / "steps" / "1_bank_for_insert.json").read_text())["seed"] == 503
    assert json.loads((out / "steps" / "7_eval_chain.json").read_text())["seed"] == 1003
    assert rep["overrides"] == [algos[1], "seed=3", "baseline=true"] and rep["preset"] == "smoke"
    for s in ("grasp_lift", "insert", "stir"):
        assert rep["stages"][s]["final"]["episodes"] == 8 and rep["stages"][s]["final"]["seed"] == 803
    assert 0 <= rep["chain"]["success"] <= 1 and rep["offline"]["iql"]["episodes"] == 8
    assert rep["offline"]["cql_bc"]["algorithm"] == "CQL+BC (CQL with a BC term)"
    assert rep["wall_s_total"] > 0 and rep["provenance"]["git_commit"]
    for name in ("report.md", "curves_grasp_lift.png", "curves_insert.png", "curves_stir.png", "cql_bc_losses.png",
                 "banks/insert_start.npz", "banks/stir_start.npz", "dataset/data/main_data.hdf5",
                 "offline/cql_bc/policy.pt", "offline/iql/policy.pt", "offline/bc/policy.pt", "train/stir/policy.pt"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    for part in ("(a1)", "(a2)", "(b)", "(c)", "(d)", "CQL+BC (CQL with a BC term) on the collected dataset",
                 "IQL on the collected dataset", "cql_bc_losses.png"):
        assert part in report, part
    for name in ("7_eval_cql_bc", "7_eval_iql", "7_eval_chain", "7_eval_ppo_full"):
        r = json.loads((out / "steps" / f"{name}.json").read_text())
        assert r["episodes"] == 8 and set(r["stage_success"]) == {"grasp_lift", "insert", "stir"}
    # the preset's observe_stage: the dataset and the offline policies see the stage (77 entries)
    assert json.loads((out / "steps" / "7_eval_iql.json").read_text())["env_config"]["observe_stage"] is True
    budget = json.loads((out / "steps" / "6_train_ppo_full.json").read_text())
    assert budget["env_steps"] >= budget["env_step_budget"]  # same env-step budget as the three stages
    # An interrupted run: the stir stage's result and the evaluations are gone, its checkpoint stays.
    for name in ("3_train_stir", "7_eval_cql_bc"):
        (out / "steps" / f"{name}.json").unlink()
    (out / "report.md").unlink()
    assert main(["run", "--preset", "smoke", "--out", str(out), "--seed", "3", "--with-baseline", *algos]) == 0
    again = capsys.readouterr().err
    assert "[1_train_grasp_lift] done earlier (cached)" in again and "[4_collect] done earlier (cached)" in again
    assert "[3_train_stir] ..." in again and "[7_eval_cql_bc] ..." in again
    assert (out / "report.md").is_file()


def test_run_with_given_stage_policies_skips_their_training(tmp_path, monkeypatch, capsys):
    # The shipped stage policies stand in for stage training; the chain (c) then solves the task.
    from pathlib import Path
    shipped = Path(__file__).resolve().parents[1] / "checkpoints"
    monkeypatch.chdir(tmp_path)
    recipe = tmp_path / "given.yaml"
    recipe.write_text("train_preset: smoke\ncollect_episodes: 8\nnum_envs: 8\noffline_preset: smoke\n"
                      "eval_episodes: 8\nbaseline: false\nvideo: false\n")
    out = tmp_path / "run"
    assert main(["run", "--preset", str(recipe), "--out", str(out), "--stage-policies", str(shipped)]) == 0
    steps = set(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"])
    assert not any("_bank_for_" in s for s in steps) and "7_eval_chain" in steps
    for k, s in enumerate(("grasp_lift", "insert", "stir")):
        r = json.loads((out / "steps" / f"{k + 1}_train_{s}.json").read_text())
        assert r["stop"] == "given" and r["env_steps"] > 0 and not (out / "train" / s).exists()
    chain = json.loads((out / "steps" / "7_eval_chain.json").read_text())
    assert chain["successes"] >= 6, chain["successes"]
    assert "given: `" in (out / "report.md").read_text()


def test_stage_policies_folder_without_policies_is_a_clear_error(tmp_path):
    from mixline.config import ConfigError
    from mixline.workflows.recipe import Pipeline, RunRecipe
    with pytest.raises(ConfigError, match="no <stage>/policy_checkpoint.pt"):
        Pipeline(RunRecipe(stage_policies=str(tmp_path)), tmp_path / "run").run()


def test_partial_stage_policies_train_the_missing_stages(tmp_path, monkeypatch, capsys):
    """Only stage 1 given: its banks are made from the given policy, stages 2 and 3 are trained."""
    monkeypatch.chdir(tmp_path)
    small = [x for kv in ("collect_episodes=4", "eval_episodes=4", "bank_episodes=8", "video=false")
             for x in ("--set", kv)]
    first = tmp_path / "first"
    assert main(["run", "--preset", "smoke", "--out", str(first), *small]) == 0
    given = tmp_path / "given"
    given.mkdir()
    (given / "grasp_lift").symlink_to(first / "train" / "grasp_lift")
    out = tmp_path / "second"
    capsys.readouterr()
    assert main(["run", "--preset", "smoke", "--out", str(out), "--stage-policies", str(given), *small]) == 0
    steps = set(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"])
    assert {"1_bank_for_insert", "2_train_insert", "3_train_stir"} <= steps and "1_eval_grasp_lift" not in steps
    assert json.loads((out / "steps" / "1_train_grasp_lift.json").read_text())["stop"] == "given"
    assert (out / "train" / "insert" / "policy_checkpoint.pt").is_file() and not (out / "train" / "grasp_lift").exists()


def test_run_set_overrides_reach_recipe_training_and_offline():
    from mixline.config import ConfigError
    from mixline.workflows.recipe import RunRecipe, with_overrides
    r = with_overrides(RunRecipe(), ["collect_episodes=32", "train.ppo.lr=1e-4", "offline.run.updates=50"])
    assert r.collect_episodes == 32 and r.offline_sets == ("run.updates=50",)
    assert all(r.train_sets[s] == ["ppo.lr=1e-4"] for s in ("grasp_lift", "insert", "stir"))
    with pytest.raises(ConfigError, match="collect_episode"):
        with_overrides(RunRecipe(), ["collect_episode=3"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        with_overrides(RunRecipe(), ["nonsense"])
    with pytest.raises(ConfigError, match="offline_algos.*distinct offline algorithms"):  # before any training
        with_overrides(RunRecipe(), ["offline_algos=[iql,foo]"])
    assert with_overrides(RunRecipe(), ["offline_algos=[cql,iql]"]).offline_algos == ["cql", "iql"]


def _scripted_training(monkeypatch, heldout: list):
    """Pipeline._train replaced by a script of held-out results, one per attempt; returns its calls."""
    from mixline.workflows.recipe import Pipeline
    calls, results = [], iter(heldout)

    def fake(self, task, run_dir, sets, seed=None, init_from=None):
        calls.append({"run_dir": run_dir, "sets": list(sets), "seed": seed, "init_from": init_from})
        return {"stop": "max_minutes", "iterations": 10, "env_steps": 100, "wall_clock_s": 1.0,
                "heldout_best": next(results)}
    monkeypatch.setattr(Pipeline, "_train", fake)
    return calls


def test_a_stalled_stage_is_retried_from_its_best_policy_with_a_fresh_seed(tmp_path, monkeypatch):
    from mixline.workflows.recipe import Pipeline, RunRecipe
    calls = _scripted_training(monkeypatch, [0.5, 0.7, 0.93])
    pipe = Pipeline(RunRecipe(seed=4, stage_target=0.9, stage_retries=2), tmp_path, log=lambda m: None)
    res = pipe._train_stage("grasp_lift", tmp_path / "train" / "grasp_lift", [])
    assert res["retries"] == 2 and res["heldout_best"] == 0.93
    assert res["run_dir"] == str(tmp_path / "train" / "grasp_lift-retry2")
    assert [c["seed"] for c in calls] == [None, 10_004, 20_004]  # the first: the recipe's own seed
    assert calls[1]["init_from"] == str(tmp_path / "train" / "grasp_lift" / "policy_checkpoint.pt")
    assert calls[2]["init_from"] == str(tmp_path / "train" / "grasp_lift-retry1" / "policy_checkpoint.pt")
    assert [a["heldout_best"] for a in res["attempts"]] == [0.5, 0.7, 0.93]


def test_a_stage_that_learned_nothing_is_retried_from_a_random_policy(tmp_path, monkeypatch):
    from mixline.workflows.recipe import Pipeline, RunRecipe
    calls = _scripted_training(monkeypatch, [0.0, 0.97])
    res = Pipeline(RunRecipe(seed=2, stage_target=0.9), tmp_path, log=lambda m: None)._train_stage(
        "insert", tmp_path / "train" / "insert", [])
    assert [c["init_from"] for c in calls] == [None, None] and [c["seed"] for c in calls] == [None, 10_002]
    assert res["retries"] == 1 and res["attempts"][1]["init_from"] is None


def test_a_resumed_stage_runs_on_the_current_budget(tmp_path):
    """Budget keys follow today's preset and overrides on resume; learning settings stay the run's."""
    from mixline.workflows.recipe import Pipeline, RunRecipe
    pipe = Pipeline(RunRecipe(train_sets={"insert": ["run.max_minutes=7"]}), tmp_path, log=lambda m: None)
    assert pipe._budget("coffee/insert", []) == ("run.max_minutes=7.0", "run.max_iterations=20000")
    assert pipe._budget("coffee/stir", [])[0] == "run.max_minutes=20.0"  # the cpu preset's


def test_a_stage_that_stays_below_target_stops_the_recipe_with_a_message(tmp_path, monkeypatch):
    from mixline.workflows.recipe import Pipeline, RunRecipe, StageFailed
    _scripted_training(monkeypatch, [0.5, 0.6])
    pipe = Pipeline(RunRecipe(stage_target=0.9, stage_retries=1), tmp_path, log=lambda m: None)
    with pytest.raises(StageFailed, match=r"stage insert: held-out success 0.600 is below stage_target 0.9 after 1 "
                                          r"retries"):
        pipe._train_stage("insert", tmp_path / "train" / "insert", [])
    calls = _scripted_training(monkeypatch, [0.95])  # at the target: no retry
    assert Pipeline(RunRecipe(), tmp_path, log=lambda m: None)._train_stage(
        "stir", tmp_path / "train" / "stir", [])["retries"] == 0 and len(calls) == 1


def test_init_from_starts_training_from_the_given_policy(tmp_path, capsys):
    from mixline.train import checkpoint
    small = [x for kv in ("run.num_envs=4", "ppo.horizon=8", "run.max_iterations=1", "wait=off")
             for x in ("--set", kv)]
    a = tmp_path / "a"
    assert main(["train", "--task", "coffee/grasp_lift", "--preset", "smoke", "--run-dir", str(a), "--quiet",
                 *small]) == 0
    b = tmp_path / "b"
    assert main(["train", "--task", "coffee/grasp_lift", "--preset", "smoke", "--run-dir", str(b), "--quiet", *small,
                 "--set", "ppo.lr=1e-12", "--set", "ppo.lr_schedule=fixed", "--set", "run.seed=9",
                 "--init-from", str(a / "policy_checkpoint.pt")]) == 0
    src, got = (checkpoint.load(a / "policy_checkpoint.pt", policy_ok=True),
                checkpoint.load(b / "checkpoints" / "latest.pt"))
    weights = [k for k in src["model"] if "norm" not in k]
    assert weights and all(torch.allclose(src["model"][k], got["model"][k], atol=1e-6) for k in weights)
    capsys.readouterr()
    assert main(["train", "--task", "coffee/full", "--preset", "smoke", "--run-dir", str(tmp_path / "c"), "--quiet",
                 *small, "--init-from", str(a / "policy_checkpoint.pt")]) == 2  # another task's policy: refused
    assert "holds a coffee/grasp_lift policy, not coffee/full" in capsys.readouterr().err


def test_the_report_names_what_each_stages_ppo_started_from():
    from mixline.report.run_report import _start
    warm = {"warm_start": {"episodes": 512, "noise": 0.3, "heldout_success": 0.984}}
    assert _start(warm) == "clone of the scripted expert (512 episodes, noise 0.3; clone alone 0.984 held-out)"
    no_eval = {"warm_start": {"episodes": 8, "noise": 0.1}}
    assert _start(no_eval) == "clone of the scripted expert (8 episodes, noise 0.1)"
    assert _start({"given": "x/policy_checkpoint.pt"}) == "given"
    assert _start({"warm_start": None}) == "random policy"


def test_a_step_stopped_by_a_signal_ends_the_run_with_one_resumable_line(monkeypatch):
    """Stage training and offline learning save and exit 130 on SIGTERM: the recipe then stops with a
    one-line message naming the step, not a traceback; a finished step's result passes through."""
    from mixline.config import ConfigError
    from mixline.workflows.offline import OfflineResult
    from mixline.workflows.recipe import _resumable

    def result(stop):
        return OfflineResult(run_dir="runs/x", algo="bc", stop=stop, updates=3, wall_clock_s=1.0, dataset="d")
    with pytest.raises(ConfigError, match="offline learning in runs/x was interrupted.*same mixline run command"):
        _resumable(result("interrupted"), "offline learning in runs/x")
    assert _resumable(result("done"), "offline learning in runs/x")["updates"] == 3


def test_a_resumed_steps_wall_clock_counts_every_session():
    """A step cut off and resumed timed only its last session; its runs' own clocks count them all."""
    from mixline.report.run_report import step_seconds
    assert step_seconds({"step_wall_s": 900.0, "stop": "done", "wall_clock_s": 1700.0}) == 1700.0  # resumed
    assert step_seconds({"step_wall_s": 420.0, "stop": "done", "wall_clock_s": 406.0}) == 420.0  # one session
    retried = {"step_wall_s": 100.0, "stop": "max_minutes", "wall_clock_s": 300.0,
               "attempts": [{"wall_clock_s": 500.0}, {"wall_clock_s": 300.0}]}
    assert step_seconds(retried) == 800.0
    assert step_seconds({"step_wall_s": 15.6, "wall_clock_s": 15.5}) == 15.6  # an evaluation: its own time


def test_report_stages_collects_one_stage_over_recipe_runs(tmp_path, capsys):
    """`mixline report stages insert RUN...`: each run's final evaluation is the `success`, its
    rolling training figure stays under a `train` key; an unfinished run is a one-line error."""
    runs = []
    for seed, ok in ((1, 250), (2, 231)):
        d = tmp_path / f"recipe-seed{seed}"
        (d / "steps").mkdir(parents=True)
        (d / "steps" / "2_train_insert.json").write_text(json.dumps(
            {"stop": "heldout_target", "iterations": 300, "env_steps": 614400, "wall_clock_s": 420.0,
             "heldout_best": 1.0, "rolling_success": 0.97, "retries": 0}))
        (d / "steps" / "2_eval_insert.json").write_text(json.dumps(
            {"success_rate": ok / 256, "success_ci95": [0.9, 1.0], "episodes": 256, "seed": seed + 800}))
        (d / "steps" / "1_bank_for_insert.json").write_text(json.dumps(
            {"source": "policy", "policy_rows": 256, "policy_success_rate": 1.0}))
        (d / "report.json").write_text(json.dumps({"preset": "cpu", "stages": {"insert": {"seed": seed}},
                                                   "provenance": {"commit": "abc"}}))
        runs.append(str(d))
    out = tmp_path / "stage-insert-seeds.json"
    assert main(["report", "stages", "insert", *runs, "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["seed"] for r in res["runs"]] == [1, 2] and res["runs"][1]["success"] == 231 / 256
    assert res["at_least_0.9"] == 2 and res["runs"][0]["train_success_rolling"] == 0.97
    assert res["runs"][0]["start_bank"]["source"] == "policy"
    capsys.readouterr()
    (tmp_path / "recipe-seed2" / "report.json").unlink()
    assert main(["report", "stages", "insert", *runs, "--json", str(out)]) == 2
    assert "not a finished mixline run" in capsys.readouterr().err

"""Held-out evaluation during training: it selects the policy and stops the run; training success
decides nothing; evaluating does not change what training does."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from mixline.config import ConfigError
from mixline.train import heldout
from mixline.train.config import make_config
from mixline.train.runner import OnPolicyRunner

SMOKE = ["run.num_envs=4", "ppo.horizon=8", "run.checkpoint_every=100", "wait=off"]


def _comparable(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if not k.startswith(("perf/", "eval/")) and k != "elapsed_s"}


def test_evaluating_does_not_change_training(tmp_path):
    """Same seed with and without held-out evaluations: the same iterations, bit for bit (the
    evaluation has its own env and seed and draws nothing from training's generators)."""
    runs = {}
    for every in (0, 2):
        cfg = make_config("coffee/grasp_lift", "smoke", [*SMOKE, "run.max_iterations=4", f"run.eval_every={every}",
                                                         "run.eval_episodes=4", "env.episode_length=20"])
        r = OnPolicyRunner(cfg, tmp_path / f"e{every}", writer=False)
        r.train()
        runs[every] = r
    assert [_comparable(x) for x in runs[0].history] == [_comparable(x) for x in runs[2].history]
    for k, v in runs[0].model.state_dict().items():
        assert torch.equal(v, runs[2].model.state_dict()[k]), k
    assert [x["iteration"] for x in runs[2].history if "eval/success" in x] == [2, 4]
    assert runs[2].heldout.seed == runs[2].cfg.run.seed + heldout.EVAL_SEED_OFFSET
    for r in runs.values():
        r.close()


def test_selection_and_stop_follow_the_heldout_figure_not_training_success(tmp_path, monkeypatch):
    """A policy that does well on training's starts (rolling success 1.0, far above stop_success)
    and badly on the held-out starts is neither selected nor allowed to stop the run; the best
    held-out iteration is selected, and the run stops after two held-out results >= the target."""
    held = iter([0.2, 0.9, 0.5, 0.96, 0.97, 0.0])
    monkeypatch.setattr(heldout.HeldOutEval, "success", lambda self, model, wait: next(held))
    cfg = make_config("coffee/grasp_lift", "smoke", [*SMOKE, "run.max_iterations=20", "run.eval_every=1",
                                                     "run.eval_episodes=4", "run.eval_target=0.95",
                                                     "run.stop_success=0.5", "run.success_window=1"])
    r = OnPolicyRunner(cfg, tmp_path / "run", writer=False)
    r.recent_success.append(True)  # training's own success says "done" ...
    r.cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, eval_every=0))
    assert r.done_reason() == "stop_success"  # ... which would stop a run without held-out evaluation,
    r.cfg = cfg
    assert r.done_reason() is None  # but not this one
    reason = r.train()
    assert reason == "eval_target" and r.iteration == 5  # 0.96 then 0.97
    assert r.best["success"] == 0.97 and r.best["iteration"] == 5
    assert [x["eval/success"] for x in r.history] == [0.2, 0.9, 0.5, 0.96, 0.97]
    selected = r.selected_state()
    assert selected["iteration"] == 5
    r.close()


def test_selected_policy_is_the_best_checkpoint(tmp_path, monkeypatch):
    """`mixline train` writes policy_checkpoint.pt from the held-out best, not from the last iteration."""
    from mixline.cli import main
    held = iter([0.8, 0.1, 0.1])
    monkeypatch.setattr(heldout.HeldOutEval, "success", lambda self, model, wait: next(held))
    out = tmp_path / "run"
    assert main(["train", "--task", "coffee/grasp_lift", "--preset", "smoke", "--run-dir", str(out), "--quiet",
                 *[x for kv in [*SMOKE, "run.max_iterations=3", "run.eval_every=1"] for x in ("--set", kv)]]) == 0
    from mixline.train import checkpoint
    pol = checkpoint.load(out / "policy_checkpoint.pt", policy_ok=True)
    best = checkpoint.load(out / "checkpoints" / "best.pt")
    last = checkpoint.load(out / "checkpoints" / "latest.pt")
    assert pol["iteration"] == best["iteration"] == 1 and last["iteration"] == 3
    for k, v in best["model"].items():
        assert torch.equal(pol["model"][k], v), k


def test_heldout_env_drops_training_aids_and_stages_2_3_need_a_heldout_bank():
    kw = heldout.heldout_env_config("coffee/grasp_lift", {"state_bank_fraction": 0.5, "state_bank": "b.npz",
                                                          "compiled": True, "gripper": "auto"}, "")
    assert kw == {"gripper": "auto", "terminate_on_success": True, "truncate_on_success": False}
    assert heldout.heldout_env_config("coffee/insert", {"state_bank": "train.npz"},
                                      "held.npz")["state_bank"] == "held.npz"
    with pytest.raises(ConfigError, match="run.eval_bank"):
        heldout.heldout_env_config("coffee/stir", {"state_bank": "train.npz"}, "")
    with pytest.raises(ConfigError, match="eval_seed"):
        make_config("coffee/grasp_lift", "smoke", ["run.seed=3", "run.eval_seed=3"])


def test_a_stage_policy_finds_its_held_out_bank_without_flags(tmp_path):
    """`mixline eval CKPT` on insert/stir: start_states_eval.npz beside the checkpoint, else the
    run's held-out bank when it is on this machine, else None (the training bank is the fallback)."""
    import types

    from mixline.workflows.evaluate import heldout_bank
    run = types.SimpleNamespace(eval_bank=str(tmp_path / "gone.npz"))
    loaded = types.SimpleNamespace(path=str(tmp_path / "policy_checkpoint.pt"), cfg=types.SimpleNamespace(run=run))
    assert heldout_bank(loaded) is None  # neither file exists
    (tmp_path / "gone.npz").write_bytes(b"x")
    assert heldout_bank(loaded) == str(tmp_path / "gone.npz")
    (tmp_path / "start_states_eval.npz").write_bytes(b"x")
    assert heldout_bank(loaded) == str(tmp_path / "start_states_eval.npz")


def test_a_bank_given_to_eval_wins_over_the_one_beside_the_checkpoint(tmp_path):
    import types

    from mixline.workflows.evaluate import eval_env_config
    (tmp_path / "start_states_eval.npz").write_bytes(b"x")
    loaded = types.SimpleNamespace(path=str(tmp_path / "policy_checkpoint.pt"), task="coffee/insert",
                                   env={"state_bank": "train.npz"}, cfg=types.SimpleNamespace(run=None))
    assert eval_env_config(loaded, "coffee/insert", {}, None)["state_bank"] == str(tmp_path / "start_states_eval.npz")
    assert eval_env_config(loaded, "coffee/insert", {"state_bank": "mine.npz"}, None)["state_bank"] == "mine.npz"
    assert eval_env_config(loaded, "coffee/insert", {}, "flag.npz")["state_bank"] == "flag.npz"

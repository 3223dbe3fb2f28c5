"""Evaluate a trained policy: `evaluate(EvalSpec(...)) -> EvalResult`.

The deterministic policy (the Gaussian mean) of a checkpoint runs on a task with the env config it
was trained with (plus overrides), episodes ending at success; the result holds success with a
95% Wilson interval, return, per-term reward means and episode lengths. Optionally it saves the
success end states as the next stage's bank, records a video, and exports the policy.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from mixline.config import ConfigError
from mixline.workflows._log import stderr_log


@dataclass(frozen=True)
class EvalSpec:
    checkpoint: str  # a checkpoint file or a run folder
    task: str | None = None  # default: the one trained on
    episodes: int = 256
    num_envs: int = 64
    seed: int = 1000  # env seed (one not seen in training)
    env: dict = field(default_factory=dict)  # env config overrides
    state_bank: str | None = None  # insert/stir: reset from this bank (default: the training one)
    wait_rule: str = "auto"  # in-episode wait rule: as trained (auto), on, off
    save_bank: str | None = None  # save the success end states here (.npz)
    export: str | None = None  # write policy.pt and policy.onnx to this folder
    video: str | None = None  # env 0's first episode as .mp4/.gif
    threads: int = 0  # physics threads (0 = all cores)
    device: str = "cpu"
    quiet: bool = False


@dataclass(frozen=True)
class EvalResult:
    task: str
    episodes: int
    successes: int
    success_rate: float
    success_ci95: list
    mean_episode_length: float
    mean_return: float
    reward_term_means: dict
    stage_success: dict
    failures: dict
    max_arm_arm_force_n: float
    max_spoon_cup_force_n: float
    batch_steps: int
    wall_clock_s: float
    checkpoint: str
    policy_kind: str  # "ppo" or "offline"
    trained_iterations: int
    trained_env_steps: int
    seed: int
    num_envs: int
    episode_length: int
    env_config: dict
    wait_rule: bool
    wait_phase: str | None
    total_wall_clock_s: float
    saved_bank: dict | None = None  # {"path", "rows"} when a bank was asked for
    export: dict | None = None
    video: str | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: v for k, v in d.items() if v is not None or k not in ("saved_bank", "export", "video")}


def check_episode_spec(episodes: int, num_envs: int, video: str | None) -> None:
    if episodes <= 0:
        raise ConfigError(f"--episodes must be positive, got {episodes}")
    if num_envs <= 0:
        raise ConfigError(f"--num-envs must be positive, got {num_envs}")
    if video and Path(video).suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--video must end in .mp4 or .gif, got '{Path(video).name}'")


def eval_env_config(loaded, task: str, overrides: dict, state_bank: str | None) -> dict:
    """The env config a policy is evaluated with on `task`: its training config (same task family),
    the overrides, episodes ending at success, no training aids; insert/stir need a bank."""
    same_family = task.split("/")[0] == loaded.task.split("/")[0]  # coffee env keys mean nothing to ant
    env_kw = {**(loaded.env if same_family else {}), **overrides}
    if task.startswith("coffee/"):  # stage tasks: an episode ends at its success
        env_kw.update(terminate_on_success=True, truncate_on_success=False)
    env_kw.pop("num_threads", None)  # a property of this machine, passed apart
    env_kw.pop("state_bank_fraction", None)  # a training aid: evaluation uses the task's own starts
    if task.split("/")[-1] not in ("insert", "stir"):
        env_kw.pop("state_bank", None)
        return env_kw
    bank = state_bank or overrides.get("state_bank") or heldout_bank(loaded)  # given > beside > run's
    if bank:
        env_kw["state_bank"] = bank
    elif not env_kw.get("state_bank") or not Path(env_kw["state_bank"]).is_file():
        raise ConfigError(f"{task} starts from a state bank: pass --state-bank FILE (no {HELDOUT_BANK} beside "
                          f"{loaded.path} and no held-out or training bank of its run on this machine)")
    return env_kw


HELDOUT_BANK = "start_states_eval.npz"  # held-out start states shipped beside a stage-2/3 policy


def heldout_bank(loaded) -> str | None:
    """The held-out start states of a stage-2/3 policy: `start_states_eval.npz` beside its checkpoint,
    else its run's `run.eval_bank` when that file is here; None when neither is (the training bank
    is then the fallback)."""
    beside = Path(loaded.path).parent / HELDOUT_BANK
    if beside.is_file():
        return str(beside)
    run = getattr(loaded.cfg, "run", None)
    eval_bank = getattr(run, "eval_bank", "")
    return eval_bank if eval_bank and Path(eval_bank).is_file() else None


def evaluate(spec: EvalSpec) -> EvalResult:
    check_episode_spec(spec.episodes, spec.num_envs, spec.video)
    import torch

    from mixline.envs.registry import make_env
    from mixline.evaluation import run_episodes, save_success_bank, summarize
    from mixline.report.video import video_recorder
    from mixline.train.actor import LoadedPolicy
    from mixline.train.export import export_onnx, export_torchscript

    log = stderr_log(spec.quiet)
    t_start = time.perf_counter()
    torch.set_num_threads(1)
    loaded = LoadedPolicy(spec.checkpoint)
    task = spec.task or loaded.task
    env_kw = eval_env_config(loaded, task, spec.env, spec.state_bank)
    env = make_env(task, num_envs=spec.num_envs, seed=spec.seed, device=spec.device, num_threads=spec.threads,
                   **env_kw)
    saved = None
    try:
        actor = loaded.actor(env, spec.wait_rule)
        wait = actor.wait
        writer, on_step = video_recorder(spec.video, env) if spec.video else (None, None)
        try:
            log(f"evaluating {loaded.path} on {task}: {spec.episodes} episodes, {spec.num_envs} envs, seed {spec.seed}")
            ep_run = run_episodes(env, actor, spec.episodes, record_success_states=bool(spec.save_bank),
                                  on_step=on_step)
        finally:
            if writer is not None:
                writer.close()
        summary = summarize(ep_run, task.split("/")[-1])
        if spec.save_bank and ep_run.success_states:
            save_success_bank(env, ep_run, spec.save_bank, {"source": f"mixline eval {task}",
                                                            "checkpoint": loaded.path, "seed": spec.seed,
                                                            "episodes": ep_run.episodes})
            saved = {"path": str(spec.save_bank), "rows": len(ep_run.success_states)}
        elif spec.save_bank:  # the result still counts; there is just nothing to save
            stderr_log(False)(f"mixline eval: no successful episodes: no state bank written to {spec.save_bank}")
            saved = {"path": None, "rows": 0}
        episode_length = env.episode_length
    finally:
        env.close()
    export = None
    if spec.export:
        out = Path(spec.export)
        onnx = export_onnx(loaded.policy, out / "policy.onnx")
        export = {"torchscript": str(export_torchscript(loaded.policy, out / "policy.pt")),
                  "onnx": str(onnx) if onnx else None}
    return EvalResult(
        **summary, checkpoint=loaded.path, policy_kind="offline" if loaded.offline else "ppo",
        trained_iterations=loaded.iteration, trained_env_steps=loaded.env_steps, seed=spec.seed,
        num_envs=spec.num_envs, episode_length=episode_length, env_config=env_kw,
        wait_rule=wait.hold if wait else False, wait_phase=wait.phase_name if wait else None,
        total_wall_clock_s=round(time.perf_counter() - t_start, 2), saved_bank=saved, export=export,
        video=str(spec.video) if spec.video else None)

"""Train a policy with PPO (+ wait training) on a task: `train(TrainSpec(...)) -> TrainResult`.

A fresh run builds its config from a preset plus overrides, builds the start banks a stage needs
(scripted expert) when none is given, warm-starts from the expert when the config asks for it, and
trains; a resumed run continues its checkpoint exactly. At the end the policy selected by held-out
evaluation is saved (policy_checkpoint.pt) and exported (TorchScript, ONNX).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from mixline.config import ConfigError
from mixline.workflows._log import progress_bar, stderr_log, train_to_end

STAGE_CHAIN = {"coffee/insert": "grasp_lift", "coffee/stir": "insert"}
TRAJECTORY_BANK_EPISODES = 128  # grasp_lift: ~47 states each (every 4th step of ~190)
# grasp_lift: every state of the expert's final approach (an arm within 6 cm, not yet holding), the
# rest every 4th. With the approach as sparse as the rest (1.3% of the starts with the cup arm within
# 2 cm), the cup arm of 3 of 5 such runs never learned to close in from 2-6 cm
# (docs/notebook/2026-12-17-and-before.md)
TRAJECTORY_BANK_NEAR_EVERY = 1
# what --resume may change: the budget
RESUME_KEYS = {"run.max_iterations", "run.max_minutes", "run.stop_success", "run.checkpoint_every"}


@dataclass(frozen=True)
class TrainSpec:
    task: str = "coffee/grasp_lift"
    preset: str = "cpu"  # smoke | cpu | gpu, or a YAML path
    sets: tuple = ()  # "section.key=value" overrides (on resume: RESUME_KEYS only)
    run_dir: str | None = None  # default runs/train/<stage>-<preset>-s<seed>
    resume: bool = False  # continue the checkpoint in run_dir
    algo: str = "ppo"  # ppo | ppo_cql (ppo.cql=true)
    bank_from: str | None = None  # "expert": build the start bank with the scripted expert
    bank_episodes: int | None = None  # expert episodes for that bank
    bank_near_every: int = TRAJECTORY_BANK_NEAR_EVERY
    init_from: str | None = None  # start from this checkpoint's policy and value weights
    quiet: bool = False


@dataclass(frozen=True)
class TrainResult:
    run_dir: str
    stop: str  # why training ended ("interrupted": saved, resumable)
    iterations: int
    env_steps: int
    wall_clock_s: float  # the run's training time over all its sessions (warm start included)
    rolling_success: float  # training episodes, for the logs; selects nothing
    wait_phase: str
    policy: str
    selected_iteration: int
    heldout_best: float | None  # the selected policy's held-out success (None: no held-out evaluation)
    policy_checkpoint: str
    onnx: str | None
    world_size: int
    ranks_in_sync: bool
    warm_start: dict | None = field(default=None)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def default_run_dir(cfg) -> Path:
    wait = "" if cfg.wait.mode == "on" else "-nowait"
    return Path("runs") / "train" / f"{cfg.task.split('/')[-1]}-{cfg.preset}{wait}-s{cfg.run.seed}"


def _with_expert_bank(cfg, run_dir: Path, episodes: int | None, log, near_every: int | None = None):
    """`cfg` with env.state_bank = a bank built by the scripted expert under run_dir: end states of
    the previous stage for insert/stir; for grasp_lift, states along its own expert episodes, from
    which env.state_bank_fraction (< 1) of the episodes start."""
    from mixline.control.banks import build_bank, build_trajectory_bank
    from mixline.train.config import TrainConfig
    bank = run_dir / "start_bank.npz"
    episodes = episodes or (TRAJECTORY_BANK_EPISODES if cfg.task == "coffee/grasp_lift" else 512)
    seed, envs = cfg.run.seed + 1000, min(64, episodes)
    if cfg.task in STAGE_CHAIN:
        log(f"building the start bank with the scripted expert -> {bank}")
        build_bank(STAGE_CHAIN[cfg.task], bank, episodes, envs, seed, log)
    elif cfg.task == "coffee/grasp_lift":
        if cfg.env.get("state_bank_fraction", 1.0) >= 1:
            raise ConfigError("--bank-from expert on coffee/grasp_lift starts some episodes from states along "
                              "expert episodes: set env.state_bank_fraction below 1 (the share of them)")
        log(f"building a bank of states along expert episodes -> {bank}")
        build_trajectory_bank("grasp_lift", bank, episodes, envs, seed, near_every=near_every, log=log,
                              gripper=cfg.env.get("gripper", "auto"))
    else:
        raise ConfigError(f"--bank-from expert is for coffee/grasp_lift, insert and stir, not {cfg.task}")
    d = cfg.to_dict()
    d["env"] = {**cfg.env, "state_bank": str(bank)}
    return TrainConfig.from_dict(d)


def _with_heldout_bank(cfg, run_dir: Path, bank_from: str | None, log):
    """insert/stir evaluated during training: `cfg` with run.eval_bank, held-out start states built
    by the scripted expert on a seed of their own (with bank_from "expert"), else a clear error."""
    from mixline.control.banks import build_bank
    from mixline.train.config import TrainConfig
    from mixline.train.heldout import eval_seed
    if bank_from != "expert":
        raise ConfigError(f"{cfg.task} is evaluated on held-out start states every run.eval_every iterations: "
                          "pass --set run.eval_bank=FILE (start states the training bank does not hold), "
                          "--bank-from expert, or --set run.eval_every=0")
    bank = run_dir / "heldout_bank.npz"
    episodes = max(64, cfg.run.eval_episodes)
    log(f"building the held-out start bank with the scripted expert -> {bank}")
    build_bank(STAGE_CHAIN[cfg.task], bank, episodes, min(64, episodes), eval_seed(cfg.run), log)
    d = cfg.to_dict()
    d["run"] = {**d["run"], "eval_bank": str(bank)}
    return TrainConfig.from_dict(d)


def _config(spec: TrainSpec, log):
    """(config, run folder, checkpoint to resume or None) of the run `spec` asks for."""
    from mixline.train import checkpoint
    from mixline.train.config import TrainConfig, check_resume_sets, make_config, parse_sets
    if spec.resume:
        if not spec.run_dir:
            raise ConfigError("--resume needs --run-dir (the folder of the run to continue)")
        ckpt = checkpoint.load(spec.run_dir)
        sets = parse_sets(list(spec.sets))
        d = ckpt["config"]
        check_resume_sets(d, sets, RESUME_KEYS)
        for s, kv in sets.items():
            d[s] = {**d[s], **kv}
        return TrainConfig.from_dict(d), Path(spec.run_dir), ckpt
    cfg = make_config(spec.task, spec.preset, (["ppo.cql=true"] if spec.algo == "ppo_cql" else []) + list(spec.sets))
    run_dir = Path(spec.run_dir) if spec.run_dir else default_run_dir(cfg)
    if (run_dir / "checkpoints" / "latest.pt").exists():
        raise ConfigError(f"run folder {run_dir} already holds a checkpoint; pass --resume to continue it "
                          "or --run-dir for a new run")
    if cfg.task in STAGE_CHAIN and not cfg.env.get("state_bank") and spec.bank_from != "expert":
        raise ConfigError(f"{cfg.task} starts from end states of coffee/{STAGE_CHAIN[cfg.task]}: pass "
                          "--set env.state_bank=FILE (e.g. from `mixline eval CKPT --save-bank FILE`) "
                          "or --bank-from expert")
    # grasp_lift with env.state_bank_fraction < 1 starts that share of its episodes from states
    # along expert episodes, built here unless a bank is given
    along = cfg.task == "coffee/grasp_lift" and cfg.env.get("state_bank_fraction", 1.0) < 1
    if (spec.bank_from == "expert" or along) and not cfg.env.get("state_bank"):
        cfg = _with_expert_bank(cfg, run_dir, spec.bank_episodes, log, spec.bank_near_every or None)
    if cfg.run.eval_every and cfg.task in STAGE_CHAIN and not cfg.run.eval_bank:
        cfg = _with_heldout_bank(cfg, run_dir, spec.bank_from, log)
    return cfg, run_dir, None


def train(spec: TrainSpec) -> TrainResult | str:
    """Train as `spec` says. Under torchrun every rank calls this; ranks other than 0 get only the
    stop reason (the same on every rank: "interrupted" when any was signalled)."""
    import torch

    from mixline import distributed
    from mixline.train import checkpoint
    from mixline.train.export import DeterministicPolicy, export_onnx, export_torchscript
    from mixline.train.runner import OnPolicyRunner

    distributed.init_from_env()  # torchrun: one env batch per rank (CPU: gloo)
    quiet = spec.quiet or not distributed.is_main()
    log = stderr_log(quiet)
    cfg, run_dir, ckpt = _config(spec, log)
    init = None
    if spec.init_from and ckpt is None:
        init = checkpoint.load(spec.init_from, policy_ok=True)
        if init.get("task") != cfg.task:
            raise ConfigError(f"--init-from {spec.init_from} holds a {init.get('task')} policy, not {cfg.task}")
        from mixline.algos.ppo import DEMONSTRATIONS
        if cfg.ppo.cql and cfg.ppo.cql_dataset == DEMONSTRATIONS:
            raise ConfigError("--init-from skips the warm start, so 'ppo.cql_dataset: demonstrations' has no D")
    runner = OnPolicyRunner(cfg, run_dir, log=log)
    if init is not None:
        runner.model.load_state_dict(init["model"])
        log(f"initialized from {spec.init_from} (iteration {init['iteration']})")
    elif ckpt is None and cfg.warm_start.episodes:
        runner.clone_expert()
    if ckpt is not None:
        runner.load_state_dict(ckpt)
        if distributed.rank() > 0:  # the checkpoint holds rank 0's envs: the others start new episodes
            runner.obs = runner.env.reset(seed=cfg.run.seed + distributed.rank() + 1000 * runner.iteration)
        log(f"resumed {run_dir} at iteration {runner.iteration} ({runner.env_steps} env steps)")
    bar = progress_bar(quiet, cfg.run.max_iterations, runner.iteration)

    def progress(rec: dict) -> None:
        if bar is None:
            return
        bar.update(1)
        bar.set_postfix({"success": f"{rec['rollout/success_rolling']:.2f}",
                         "steps/s": f"{rec['perf/env_steps_per_s']:.0f}", "phase": rec["wait/phase_name"],
                         "return": f"{rec.get('rollout/return', float('nan')):.1f}"}, refresh=False)

    reason, in_sync = train_to_end(runner, bar, progress)
    if not distributed.is_main():
        return reason
    selected = runner.selected_state()  # the held-out best, when evaluations ran
    checkpoint.save_policy(run_dir / "policy_checkpoint.pt", selected)
    runner.model.load_state_dict(selected["model"])
    policy = DeterministicPolicy(runner.model.cpu()).eval()
    torch.set_num_threads(1)
    export_torchscript(policy, run_dir / "policy.pt")
    onnx = export_onnx(policy, run_dir / "policy.onnx")
    return TrainResult(
        run_dir=str(run_dir), stop=reason, iterations=runner.iteration, env_steps=runner.env_steps,
        wall_clock_s=round(runner.elapsed_s, 1),
        rolling_success=runner.history[-1]["rollout/success_rolling"] if runner.history else 0.0,
        wait_phase=runner.wait.phase_name, policy=str(run_dir / "policy.pt"),
        selected_iteration=selected["iteration"],
        heldout_best=runner.best["success"] if runner.best["success"] >= 0 else None,
        policy_checkpoint=str(run_dir / "policy_checkpoint.pt"), onnx=str(onnx) if onnx else None,
        world_size=distributed.world_size(), ranks_in_sync=in_sync, warm_start=runner.warm_start)

"""`mixline train`: PPO with wait training on a task, from a preset plus `--set` overrides."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mixline.config import ConfigError

STAGE_CHAIN = {"coffee/insert": "grasp_lift", "coffee/stir": "insert"}
TRAJECTORY_BANK_EPISODES = 128  # grasp_lift: ~47 states each (every 4th step of ~190)
# grasp_lift: every state of the expert's final approach (an arm within 6 cm, not yet holding), the
# rest every 4th. With the approach as sparse as the rest (1.3% of the starts with the cup arm within
# 2 cm), the cup arm of 3 of 5 such runs never learned to close in from 2-6 cm (docs/notebook/2026-12-17-and-before.md)
TRAJECTORY_BANK_NEAR_EVERY = 1


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train a policy with PPO (+ wait training)",
        description="Trains PPO on a task. The preset (mixline/configs/train/<preset>.yaml) sets env count, horizon, "
                    "minibatches, wait phases and budgets; --set section.key=value overrides any key "
                    "(sections run, ppo, wait, env; 'wait=off' switches wait training off). Writes "
                    "RUN_DIR/{config.json,history.jsonl,tb/,checkpoints/latest.pt,policy.pt}; --resume continues "
                    "RUN_DIR's checkpoint exactly where it stopped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="coffee/grasp_lift", help="registered task name")
    p.add_argument("--preset", default="cpu", help="smoke | cpu | gpu, or a path to a YAML preset")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. ppo.lr=3e-4, run.num_envs=128, env.gripper=auto, wait=off")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/train/<stage>-<preset>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --run-dir")
    p.add_argument("--algo", choices=("ppo", "ppo_cql"), default="ppo",
                   help="ppo_cql: CQL+PPO (ppo.cql=true; D = ppo.cql_dataset or the agent's own earlier rollouts)")
    p.add_argument("--bank-from", choices=("expert",), default=None,
                   help="insert/stir: build the start state bank with the scripted expert "
                        "(otherwise pass --set env.state_bank=FILE, e.g. from `mixline eval --save-bank`); "
                        "grasp_lift: start env.state_bank_fraction of the episodes from states along expert episodes "
                        "(built without this flag too when the fraction is below 1)")
    p.add_argument("--bank-episodes", type=int, default=None,
                   help=f"expert episodes for the bank (default: 512; grasp_lift: {TRAJECTORY_BANK_EPISODES})")
    p.add_argument("--bank-near-every", type=int, default=TRAJECTORY_BANK_NEAR_EVERY,
                   help="grasp_lift: keep every N-th state of the expert's final approach (an arm within 6 cm "
                        "of its grasp site, not yet holding) in the bank, the other states every 4th; 0: every 4th too")
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="start from this checkpoint's policy and value weights (and normalizers), everything else "
                        "new: seed, optimizer, envs, budget (how the recipe retries a stalled stage)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


RESUME_KEYS = {"run.max_iterations", "run.max_minutes", "run.stop_success", "run.checkpoint_every"}


def _default_run_dir(cfg) -> Path:
    wait = "" if cfg.wait.mode == "on" else "-nowait"
    return Path("runs") / "train" / f"{cfg.task.split('/')[-1]}-{cfg.preset}{wait}-s{cfg.run.seed}"


def _with_expert_bank(cfg, run_dir: Path, episodes: int | None, log, near_every: int | None = None):
    """`cfg` with env.state_bank = a bank built by the scripted expert under run_dir: end states of
    the previous stage for insert/stir; for grasp_lift, states along its own expert episodes, from
    which env.state_bank_fraction (< 1) of the episodes start."""
    from mixline.control.expert import build_bank, build_trajectory_bank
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


def _with_heldout_bank(cfg, run_dir: Path, args, log):
    """insert/stir evaluated during training: `cfg` with run.eval_bank, held-out start states built
    by the scripted expert on a seed of their own (with --bank-from expert), else a clear error."""
    from mixline.control.expert import build_bank
    from mixline.train.config import TrainConfig
    from mixline.train.heldout import eval_seed
    if args.bank_from != "expert":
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


def run(args) -> int:
    import torch

    from mixline import distributed
    from mixline.train import checkpoint
    from mixline.train.config import TrainConfig, make_config, parse_sets
    from mixline.train.export import DeterministicPolicy, export_onnx, export_torchscript
    from mixline.train.runner import OnPolicyRunner

    distributed.init_from_env()  # torchrun: one env batch per rank (CPU: gloo)
    if not distributed.is_main():
        args.quiet = True

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    ckpt = None
    if args.resume:
        if not args.run_dir:
            raise ConfigError("--resume needs --run-dir (the folder of the run to continue)")
        ckpt = checkpoint.load(args.run_dir)
        sets = parse_sets(args.sets)
        changed = {f"{s}.{k}" for s, kv in sets.items() for k in kv}
        if changed - RESUME_KEYS:
            raise ConfigError(f"--resume can only change {sorted(RESUME_KEYS)}, not {sorted(changed - RESUME_KEYS)}")
        d = ckpt["config"]
        for s, kv in sets.items():
            d[s] = {**d[s], **kv}
        cfg = TrainConfig.from_dict(d)
        run_dir = Path(args.run_dir)
    else:
        cfg = make_config(args.task, args.preset, (["ppo.cql=true"] if args.algo == "ppo_cql" else []) + args.sets)
        run_dir = Path(args.run_dir) if args.run_dir else _default_run_dir(cfg)
        if (run_dir / "checkpoints" / "latest.pt").exists():
            raise ConfigError(f"run folder {run_dir} already holds a checkpoint; pass --resume to continue it "
                              "or --run-dir for a new run")
        if cfg.task in STAGE_CHAIN and not cfg.env.get("state_bank") and args.bank_from != "expert":
            raise ConfigError(f"{cfg.task} starts from end states of coffee/{STAGE_CHAIN[cfg.task]}: pass "
                              "--set env.state_bank=FILE (e.g. from `mixline eval CKPT --save-bank FILE`) "
                              "or --bank-from expert")
        # grasp_lift with env.state_bank_fraction < 1 (the cpu preset) starts that share of its
        # episodes from states along expert episodes, built here unless a bank is given
        along = cfg.task == "coffee/grasp_lift" and cfg.env.get("state_bank_fraction", 1.0) < 1
        if (args.bank_from == "expert" or along) and not cfg.env.get("state_bank"):
            cfg = _with_expert_bank(cfg, run_dir, args.bank_episodes, log, args.bank_near_every or None)
        if cfg.run.eval_every and cfg.task in STAGE_CHAIN and not cfg.run.eval_bank:
            cfg = _with_heldout_bank(cfg, run_dir, args, log)

    init = None
    if args.init_from and ckpt is None:
        init = checkpoint.load(args.init_from, policy_ok=True)
        if init.get("task") != cfg.task:
            raise ConfigError(f"--init-from {args.init_from} holds a {init.get('task')} policy, not {cfg.task}")
    runner = OnPolicyRunner(cfg, run_dir, log=log)
    if init is not None:
        runner.model.load_state_dict(init["model"])
        log(f"initialized from {args.init_from} (iteration {init['iteration']})")
    elif ckpt is None and cfg.warm_start.episodes:
        runner.clone_expert()
    if ckpt is not None:
        runner.load_state_dict(ckpt)
        if distributed.rank() > 0:  # the checkpoint holds rank 0's envs: the others start new episodes
            runner.obs = runner.env.reset(seed=cfg.run.seed + distributed.rank() + 1000 * runner.iteration)
        log(f"resumed {run_dir} at iteration {runner.iteration} ({runner.env_steps} env steps)")
    bar = None
    if not args.quiet:
        from tqdm import tqdm
        bar = tqdm(total=cfg.run.max_iterations, initial=runner.iteration, unit="it", dynamic_ncols=True,
                   file=sys.stderr)

    def progress(rec: dict) -> None:
        if bar is None:
            return
        bar.update(1)
        bar.set_postfix({"success": f"{rec['rollout/success_rolling']:.2f}",
                         "steps/s": f"{rec['perf/env_steps_per_s']:.0f}", "phase": rec["wait/phase_name"],
                         "return": f"{rec.get('rollout/return', float('nan')):.1f}"}, refresh=False)

    try:
        reason = runner.train(progress)
        in_sync = runner.ranks_in_sync()
    finally:
        if bar is not None:
            bar.close()
        runner.close()
    if not distributed.is_main():
        return 0 if reason != "interrupted" else 130
    selected = runner.selected_state()  # the held-out best, when evaluations ran
    checkpoint.save_policy(run_dir / "policy_checkpoint.pt", selected)
    runner.model.load_state_dict(selected["model"])
    policy = DeterministicPolicy(runner.model.cpu()).eval()
    torch.set_num_threads(1)
    export_torchscript(policy, run_dir / "policy.pt")
    onnx = export_onnx(policy, run_dir / "policy.onnx")
    summary = {"run_dir": str(run_dir), "stop": reason, "iterations": runner.iteration,
               "env_steps": runner.env_steps, "wall_clock_s": round(runner.elapsed_s, 1),
               "rolling_success": runner.history[-1]["rollout/success_rolling"] if runner.history else 0.0,
               "wait_phase": runner.wait.phase_name, "policy": str(run_dir / "policy.pt"),
               "selected_iteration": selected["iteration"],
               "heldout_best": runner.best["success"] if runner.best["success"] >= 0 else None,
               "policy_checkpoint": str(run_dir / "policy_checkpoint.pt"),
               "onnx": str(onnx) if onnx else None, "world_size": distributed.world_size(),
               "ranks_in_sync": in_sync, "warm_start": runner.warm_start}
    print(json.dumps(summary))
    return 0 if reason != "interrupted" else 130

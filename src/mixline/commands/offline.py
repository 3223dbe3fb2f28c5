"""`mixline offline`: CQL (or behaviour cloning) from a Minari dataset, with progress, TensorBoard,
atomic checkpoints and --resume; exports the deterministic policy."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mixline.config import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "offline", help="learn a policy offline from a dataset (CQL on SAC, or BC)",
        description="Trains CQL(H) on SAC (twin Q, automatic entropy, importance-sampled logsumexp over random "
                    "and policy actions, Lagrange alpha' with a target gap, optional BC warm start) or a "
                    "behaviour-cloning baseline (--algo bc) on a dataset written by `mixline collect`. "
                    "Observations are normalized by the dataset's statistics inside the policy.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", default=None, help="dataset folder (from mixline collect)")
    p.add_argument("--algo", choices=("cql", "cql_bc", "iql", "bc"), default="cql",
                   help="cql: CQL(H) on SAC; cql_bc: CQL with a BC term (CQL+BC); iql: implicit Q-learning; "
                        "bc: behaviour cloning")
    p.add_argument("--preset", default="cpu", help="mixline/configs/offline/<preset>.yaml or a YAML path")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (sections run, cql)")
    p.add_argument("--run-dir", default=None, help="default: runs/offline/<algo>-<preset>-s<seed>")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline import distributed
    from mixline.train.export import export_onnx, export_torchscript
    from mixline.train.offline import OfflineConfig, OfflineRunner, load_offline, make_offline_config

    distributed.init_from_env()  # torchrun: data-parallel over dataset shards (CPU: gloo)
    if not distributed.is_main():
        args.quiet = True

    def log(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    if args.resume:
        if not args.run_dir:
            raise ConfigError("--resume needs --run-dir")
        ckpt = load_offline(args.run_dir)
        cfg = OfflineConfig.from_dict(ckpt["config"])
        if args.sets:  # only the budget may change on resume
            from mixline.train.config import merge_sections, parse_sets
            over = parse_sets(args.sets, ("run", "cql"))
            if set(over) - {"run"} or set(over.get("run", {})) - {"updates", "max_minutes"}:
                raise ConfigError("--resume can only change run.updates and run.max_minutes")
            cfg = type(cfg).from_dict(merge_sections(cfg.to_dict(), over))
        run_dir = Path(args.run_dir)
    else:
        if not args.dataset:
            raise ConfigError("--dataset is required (a folder written by mixline collect)")
        cfg = make_offline_config(args.dataset, args.preset, [f"cql.algo={args.algo}", *args.sets])
        run_dir = Path(args.run_dir or f"runs/offline/{cfg.cql.algo}-{Path(args.preset).stem}-s{cfg.run.seed}")
        if (run_dir / "checkpoints" / "latest.pt").exists():
            raise ConfigError(f"{run_dir} already holds a checkpoint; use --resume or another --run-dir")
    runner = OfflineRunner(cfg, run_dir, log=log)
    if args.resume:
        runner.load_state_dict(ckpt)
    log(f"{cfg.cql.algo} on {cfg.dataset}: {runner.size} transitions, obs {runner.obs_dim}, actions "
        f"{runner.action_dim}; {cfg.run.updates} updates -> {run_dir}")
    bar = None
    if not args.quiet:
        from tqdm import tqdm
        bar = tqdm(total=cfg.run.updates, initial=runner.steps, unit="upd", dynamic_ncols=True, file=sys.stderr)

    def progress(rec):
        if bar is not None:
            bar.update(rec["update"] - bar.n)
            shown = {k.split("/")[-1]: f"{rec[k]:.3g}" for k in ("loss/actor", "cql/gap", "cql/alpha_prime")
                     if k in rec}
            bar.set_postfix(shown, refresh=False)

    try:
        reason = runner.train(progress)
        in_sync = runner.ranks_in_sync()
    finally:
        if bar is not None:
            bar.close()
        runner.close()
    if not distributed.is_main():
        return 130 if reason == "interrupted" else 0
    ts = export_torchscript(runner.algo.actor, run_dir / "policy.pt")
    onnx = export_onnx(runner.algo.actor, run_dir / "policy.onnx")
    result = {"run_dir": str(run_dir), "algo": cfg.cql.algo, "stop": reason, "updates": runner.steps,
              "wall_clock_s": round(runner.elapsed_s, 1), "dataset": cfg.dataset,
              "last": runner.history[-1] if runner.history else {}, "policy": str(ts),
              "onnx": str(onnx) if onnx else None, "world_size": distributed.world_size(), "ranks_in_sync": in_sync}
    print(json.dumps(result, indent=None if not args.json else 2))
    return 130 if reason == "interrupted" else 0

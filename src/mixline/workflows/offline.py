"""Learn a policy offline from a dataset written by `collect_dataset`:
`learn_offline(OfflineSpec(...)) -> OfflineResult`.

Algorithms: CQL(H) on SAC (`cql`), CQL with a BC term (`cql_bc`), CQL's critics with an
advantage-weighted actor (`cql_awr`), implicit Q-learning (`iql`),
behaviour cloning (`bc`) and filtered BC (`filtered_bc`: BC on the successful episodes only,
`run.episodes=successful`), with the offline presets (mixline/configs/offline/) plus overrides.
Observations are normalized by the dataset's statistics inside the policy; the deterministic
policy is exported (TorchScript, ONNX). A resumed run continues its checkpoint exactly.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from mixline.config import ConfigError
from mixline.workflows._log import progress_bar, stderr_log, train_to_end

ALGOS = ("cql", "cql_bc", "cql_awr", "iql", "bc", "filtered_bc")
IMITATION = ("bc", "filtered_bc")  # copy the data's actions: the baselines offline RL must beat
# named variants of a learner: (its cql.algo, the overrides that make it)
VARIANTS = {"filtered_bc": ("bc", ("run.episodes=successful",))}


def algo_name(cfg) -> str:
    """What an offline config learns, by name (filtered BC is BC on the successful episodes)."""
    return "filtered_bc" if cfg.cql.algo == "bc" and cfg.run.episodes == "successful" else cfg.cql.algo
RESUME_KEYS = {"run.updates", "run.max_minutes"}  # what --resume may change: the budget


@dataclass(frozen=True)
class OfflineSpec:
    dataset: str | None = None  # dataset folder (from collect); not needed to resume
    algo: str = "cql"
    preset: str = "cpu"  # mixline/configs/offline/<preset>.yaml or a YAML path
    sets: tuple = ()  # "section.key=value" overrides (sections run, cql)
    run_dir: str | None = None  # default runs/offline/<algo>-<preset>-s<seed>
    resume: bool = False
    quiet: bool = False


@dataclass(frozen=True)
class OfflineResult:
    run_dir: str
    algo: str
    stop: str  # why learning ended ("interrupted": saved, resumable)
    updates: int
    wall_clock_s: float  # over all sessions of the run
    dataset: str
    last: dict = field(default_factory=dict)  # the last logged metrics
    policy: str = ""
    policy_checkpoint: str = ""  # the slim checkpoint (actor, config, dataset metadata)
    onnx: str | None = None
    world_size: int = 1
    ranks_in_sync: bool = True

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _config(spec: OfflineSpec):
    from mixline.train.config import check_resume_sets, merge_sections, parse_sets
    from mixline.train.offline import OfflineConfig, load_offline, make_offline_config
    if spec.resume:
        if not spec.run_dir:
            raise ConfigError("--resume needs --run-dir")
        ckpt = load_offline(spec.run_dir)
        cfg = OfflineConfig.from_dict(ckpt["config"])
        if spec.sets:  # only the budget may change on resume
            over = parse_sets(list(spec.sets), ("run", "cql"))
            check_resume_sets(ckpt["config"], over, RESUME_KEYS)
            cfg = type(cfg).from_dict(merge_sections(cfg.to_dict(), over))
        return cfg, Path(spec.run_dir), ckpt
    if not spec.dataset:
        raise ConfigError("--dataset is required (a folder written by mixline collect)")
    if spec.algo not in ALGOS:
        raise ConfigError(f"unknown offline algorithm {spec.algo!r} (known: {list(ALGOS)})")
    algo, extra = VARIANTS.get(spec.algo, (spec.algo, ()))
    cfg = make_offline_config(spec.dataset, spec.preset, [f"cql.algo={algo}", *extra, *spec.sets])
    run_dir = Path(spec.run_dir or f"runs/offline/{algo_name(cfg)}-{Path(spec.preset).stem}-s{cfg.run.seed}")
    if (run_dir / "checkpoints" / "latest.pt").exists():
        raise ConfigError(f"{run_dir} already holds a checkpoint; use --resume or another --run-dir")
    return cfg, run_dir, None


def learn_offline(spec: OfflineSpec) -> OfflineResult | str:
    """Learn as `spec` says. Under torchrun every rank calls this; ranks other than 0 get only the
    stop reason (the same on every rank: "interrupted" when any was signalled)."""
    from mixline import distributed
    from mixline.train.export import export_onnx, export_torchscript
    from mixline.train.offline import OfflineRunner, save_offline_policy

    distributed.init_from_env()  # torchrun: data-parallel over dataset shards (CPU: gloo)
    quiet = spec.quiet or not distributed.is_main()
    log = stderr_log(quiet)
    cfg, run_dir, ckpt = _config(spec)
    runner = OfflineRunner(cfg, run_dir, log=log)
    if ckpt is not None:
        runner.load_state_dict(ckpt)
    log(f"{cfg.cql.algo} on {cfg.dataset}: {runner.size} transitions, obs {runner.obs_dim}, actions "
        f"{runner.action_dim}; {cfg.run.updates} updates -> {run_dir}")
    bar = progress_bar(quiet, cfg.run.updates, runner.steps, unit="upd")

    def progress(rec):
        if bar is not None:
            bar.update(rec["update"] - bar.n)
            shown = {k.split("/")[-1]: f"{rec[k]:.3g}" for k in ("loss/actor", "cql/gap", "cql/alpha_prime")
                     if k in rec}
            bar.set_postfix(shown, refresh=False)

    reason, in_sync = train_to_end(runner, bar, progress)
    if not distributed.is_main():
        return reason
    save_offline_policy(run_dir / "policy_checkpoint.pt", runner.state_dict())
    actor = copy.deepcopy(runner.algo.actor).cpu()  # exported for the CPU (runs anywhere)
    ts = export_torchscript(actor, run_dir / "policy.pt")
    onnx = export_onnx(actor, run_dir / "policy.onnx")
    return OfflineResult(run_dir=str(run_dir), algo=algo_name(cfg), stop=reason, updates=runner.steps,
                         wall_clock_s=round(runner.elapsed_s, 1), dataset=cfg.dataset,
                         last=runner.history[-1] if runner.history else {}, policy=str(ts),
                         policy_checkpoint=str(run_dir / "policy_checkpoint.pt"),
                         onnx=str(onnx) if onnx else None, world_size=distributed.world_size(),
                         ranks_in_sync=in_sync)

"""The Mixline recipe end to end (`mixline run`): stage 1 (PPO with wait training) → its success
states → stage 2 → its success states → stage 3 → collect the whole-task dataset with the chained
stage policies → CQL (and BC) offline → evaluate on coffee/full → report.

Every step writes its result to `<out>/steps/<name>.json` when it completes; a step whose result
exists is skipped, so an interrupted run resumes at the step it was in (a training step that was
cut off continues from its last checkpoint). The steps call the workflow functions a user's commands
call (`mixline train/eval/collect/offline`), with the settings of a run preset
(mixline/configs/run/<preset>.yaml).

With `stage_policies` (e.g. the shipped `checkpoints/`), the stages found there are taken as given
and not trained; the rest of the recipe is unchanged.

When a stage policy yields fewer success states than `min_bank_rows` for the next stage's start
bank, the bank is built by the scripted expert instead and the report says so: a later stage can
still be trained and measured, but the chain is then not Mixline's as a whole.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from mixline.config import ConfigError, apply_overrides, preset_dir
from mixline.data.atomic import atomic_write_text
from mixline.train.provenance import current
from mixline.workflows.collect import STAGE_ONLY_KEYS, CollectSpec, collect_dataset
from mixline.workflows.evaluate import EvalSpec, evaluate
from mixline.workflows.offline import IMITATION, OfflineSpec, learn_offline
from mixline.workflows.training import TrainSpec, train

RUN_PRESETS = preset_dir("run")
STAGES = ("grasp_lift", "insert", "stir")


class StageFailed(ConfigError):
    """A stage stayed below its held-out target after its retries (the run stops, resumable)."""


@dataclass(frozen=True)
class RunRecipe:
    train_preset: str = "cpu"  # mixline/configs/train preset for the stages and the PPO-on-full baseline
    train_sets: dict = field(default_factory=dict)  # per stage: extra --set items
    bank_episodes: int = 256  # evaluation episodes whose success states form the next stage's bank
    min_bank_rows: int = 16
    collect_episodes: int = 256
    collect_source: str = "policies"  # policies | mixed
    # The dataset (and so the offline policies) observe the stage worked on (env.observe_stage).
    observe_stage: bool = False
    expert_fraction: float = 0.5
    num_envs: int = 64
    offline_preset: str = "cpu"
    offline_sets: tuple = ()
    # offline learners of the dataset, each evaluated on the whole task: IQL (the recipe's offline-RL
    # policy; on seeds 2 and 3's data 234 and 221 of 256, on seed 1's 254/256 at its first defaults,
    # where CQL+BC reached 38/256) and BC, the baseline it must beat. Others by name, e.g.
    # --set offline_algos=[iql,cql,cql_bc,bc]
    offline_algos: tuple = ("iql", "bc")
    eval_episodes: int = 256
    eval_seed: int = -1  # whole-task evaluations (-1: derived from `seed`, see `seeds()`)
    eval_episode_length: int = 0  # whole-task episode length for collect and evaluations (0 = the task's)
    baseline: bool = False  # (d) PPO on coffee/full from scratch with the stages' env-step budget (opt-in)
    video: bool = True
    # A stage whose held-out success stays below stage_target at its budget is continued from its best
    # checkpoint with a fresh seed, at most stage_retries times; then the run stops with a message.
    # (Stages trained without held-out evaluation, e.g. the smoke preset, are taken as they end.)
    stage_target: float = 0.9
    stage_retries: int = 2
    seed: int = 0  # drives every step; each step's own seed is derived from it (`seeds()`)
    # Folder with trained stage policies (<dir>/<stage>/policy_checkpoint.pt or a run folder per stage,
    # e.g. the shipped `checkpoints`): those stages are taken as given instead of trained.
    stage_policies: str = ""

    def validate(self) -> None:
        from mixline.config import require
        from mixline.workflows.offline import ALGOS
        algos = list(self.offline_algos)
        require(bool(algos) and set(algos) <= set(ALGOS) and len(set(algos)) == len(algos),
                f"run key 'offline_algos' must name distinct offline algorithms of {list(ALGOS)}, got {algos}")
        require(self.collect_source in ("policies", "mixed"),
                f"run key 'collect_source' must be policies or mixed, got {self.collect_source!r}")

    def seeds(self) -> dict[str, int]:
        """Every seed of the run, derived from `seed` (recorded in report.json). Training of each
        stage and the offline learners use `seed` itself; evaluations held out during training
        derive theirs inside training (run.seed + 100003)."""
        s = self.seed
        return {"train": s, "bank": s + 500, "heldout_bank": s + 600, "expert_bank": s + 700,
                "collect": s + 1, "offline": s, "stage_eval": s + 800,
                "eval": self.eval_seed if self.eval_seed >= 0 else s + 1000}

    @classmethod
    def load(cls, preset: str) -> RunRecipe:
        path = Path(preset) if preset.endswith((".yaml", ".yml")) else RUN_PRESETS / f"{preset}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in RUN_PRESETS.glob("*.yaml"))
            raise ConfigError(f"unknown run preset '{preset}' (no file {path}; known: {known})")
        data = yaml.safe_load(path.read_text()) or {}
        for key in ("offline_sets", "offline_algos"):
            if key in data:
                data[key] = tuple(data[key])
        return apply_overrides(cls(), data, where="run preset")


def with_overrides(recipe: RunRecipe, items: list[str]) -> RunRecipe:
    """`recipe` with `--set` items applied: KEY=VALUE sets a recipe key (e.g. collect_episodes=128);
    train.SECTION.KEY=VALUE is passed to every stage's training (e.g. train.ppo.lr=1e-4);
    offline.SECTION.KEY=VALUE to the offline learners (e.g. offline.run.updates=2000)."""
    import dataclasses
    train, offline, plain = [], [], {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got '{item}'")
        if key.startswith("train."):
            train.append(f"{key[len('train.'):]}={value}")
        elif key.startswith("offline."):
            offline.append(f"{key[len('offline.'):]}={value}")
        else:
            plain[key] = yaml.safe_load(value)
    out = apply_overrides(recipe, plain, where="--set") if plain else recipe
    if train:
        sets = {s: [*out.train_sets.get(s, []), *train] for s in STAGES}
        out = dataclasses.replace(out, train_sets={**out.train_sets, **sets})
    if offline:
        out = dataclasses.replace(out, offline_sets=(*out.offline_sets, *offline))
    return out


def _resumable(result, what: str) -> dict:
    """The dict of a training or offline `result`; one resumable line when it was stopped by a signal."""
    res = result.to_dict()
    if res.get("stop") == "interrupted":
        raise ConfigError(f"{what} was interrupted (checkpoint saved); run the same mixline run command "
                          "again to continue")
    return res


class Pipeline:
    def __init__(self, recipe: RunRecipe, out, log=print, preset: str = "", overrides: tuple = ()):
        self.r, self.out, self.log = recipe, Path(out), log
        self.preset, self.overrides = preset, tuple(overrides)  # for report.json
        self.steps_dir = self.out / "steps"
        self.results: dict[str, dict] = {}

    # -- step bookkeeping -------------------------------------------------------------------
    def step(self, name: str, fn) -> dict:
        path = self.steps_dir / f"{name}.json"
        if path.is_file():
            self.results[name] = json.loads(path.read_text())
            self.log(f"[{name}] done earlier (cached)")
            return self.results[name]
        self.log(f"[{name}] ...")
        t0 = time.perf_counter()
        res = fn()
        res["step_wall_s"] = round(time.perf_counter() - t0, 1)
        res["step_commit"] = current()["git_commit"]  # the code that produced this step
        atomic_write_text(path, json.dumps(res, indent=1, default=str))
        self.results[name] = res
        self.log(f"[{name}] finished in {res['step_wall_s']:.0f} s")
        return res

    def _train(self, task: str, run_dir: Path, sets: list[str], seed: int | None = None,
               init_from: str | None = None) -> dict:
        if (run_dir / "checkpoints" / "latest.pt").exists():  # cut off earlier: continue it, on today's budget
            spec = TrainSpec(run_dir=str(run_dir), resume=True, quiet=True, sets=self._budget(task, sets))
        else:
            seed = self.r.seed if seed is None else seed
            spec = TrainSpec(task=task, preset=self.r.train_preset, run_dir=str(run_dir), init_from=init_from,
                             sets=(f"run.seed={seed}", *self.r.train_sets.get(task.split("/")[-1], []), *sets),
                             quiet=True)
        return _resumable(train(spec), f"training of {task} in {run_dir}")

    def _budget(self, task: str, sets: list[str]) -> tuple[str, ...]:
        """The budget keys (run.max_minutes, run.max_iterations) of a stage under the current preset
        and overrides: a resumed stage runs on them (its learning settings stay its own)."""
        from mixline.train.config import make_config
        cfg = make_config(task, self.r.train_preset, [*self.r.train_sets.get(task.split("/")[-1], []), *sets])
        return (f"run.max_minutes={cfg.run.max_minutes}", f"run.max_iterations={cfg.run.max_iterations}")

    def _train_stage(self, stage: str, run_dir: Path, sets: list[str]) -> dict:
        """A stage trained to its held-out target: a stalled run is continued from the best policy so
        far with a fresh seed (`stage_retries` times at most); a stage that still falls short stops
        the recipe (rerunning the command continues where it stopped)."""
        r, task = self.r, f"coffee/{stage}"
        attempts = [{**self._train(task, run_dir, sets), "run_dir": str(run_dir)}]

        def held(a: dict) -> float | None:
            return a.get("heldout_best")

        def best() -> dict:
            return max(attempts, key=lambda a: held(a) or 0.0)

        while held(best()) is not None and held(best()) < r.stage_target and len(attempts) <= r.stage_retries:
            k = len(attempts)
            # continue from the best policy so far; one that never succeeded held-out gives nothing to
            # continue from (e.g. a policy that learned to hover short of the goal): start afresh
            src = Path(best()["run_dir"]) / "policy_checkpoint.pt" if held(best()) > 0 else None
            retry_dir = run_dir.with_name(f"{stage}-retry{k}")
            self.log(f"[{stage}] held-out success {held(best()):.3f} < {r.stage_target}: retry {k} of "
                     f"{r.stage_retries} from {src or 'scratch (the preset start)'}, seed {r.seed + 10_000 * k}")
            res = self._train(task, retry_dir, sets, seed=r.seed + 10_000 * k, init_from=str(src) if src else None)
            attempts.append({**res, "run_dir": str(retry_dir), "init_from": str(src) if src else None})
        chosen = best()
        if held(chosen) is not None and held(chosen) < r.stage_target:
            raise StageFailed(f"stage {stage}: held-out success {held(chosen):.3f} is below stage_target "
                              f"{r.stage_target} after {len(attempts) - 1} retries (runs: "
                              f"{', '.join(a['run_dir'] for a in attempts)}); nothing later was built. Rerun the "
                              "same command to continue, or raise stage_retries / lower stage_target with --set")
        return {**chosen, "retries": len(attempts) - 1,
                "attempts": [{k: a.get(k) for k in ("run_dir", "stop", "iterations", "env_steps", "wall_clock_s",
                                                     "heldout_best", "init_from")} for a in attempts]}

    def _bank(self, stage: str, policy_dir: Path, bank: Path, seed: int, expert_seed: int) -> dict:
        """The next stage's start bank: success end states of `stage`'s policy on `seed`."""
        from mixline.control.banks import build_bank
        res = evaluate(EvalSpec(str(policy_dir), episodes=self.r.bank_episodes, num_envs=self.r.num_envs, seed=seed,
                                save_bank=str(bank), state_bank=str(self._banks[stage]) if stage in self._banks
                                else None, quiet=True))
        rows = res.saved_bank["rows"]
        out = {"stage": stage, "policy_success_rate": res.success_rate, "policy_rows": rows, "source": "policy",
               "seed": seed}
        if rows < self.r.min_bank_rows:
            self.log(f"[bank after {stage}] the policy gave {rows} success states (< {self.r.min_bank_rows}): "
                     "building the bank with the scripted expert")
            build_bank(stage, bank, self.r.bank_episodes, self.r.num_envs, expert_seed)
            out["source"] = "expert (fallback)"
        out["path"] = str(bank)
        return out

    def _eval_stage(self, stage: str, policy_dir: Path, seed: int) -> dict:
        """A stage policy alone: stage 1 from home starts, stages 2 and 3 from their held-out bank."""
        res = evaluate(EvalSpec(str(policy_dir), episodes=self.r.eval_episodes, num_envs=self.r.num_envs, seed=seed,
                                state_bank=str(self._heldout[stage]) if stage in self._heldout else None, quiet=True))
        return res.to_dict()

    def given_policies(self) -> dict[str, Path]:
        """Stage -> policy checkpoint of the stages taken from `stage_policies`."""
        if not self.r.stage_policies:
            return {}
        root, out = Path(self.r.stage_policies), {}
        for s in STAGES:
            for cand in (root / s / "policy_checkpoint.pt", root / s / "checkpoints" / "latest.pt"):
                if cand.is_file():
                    out[s] = cand
                    break
        if not out:
            raise ConfigError(f"stage_policies {root}: no <stage>/policy_checkpoint.pt or <stage>/checkpoints/"
                              f"latest.pt for any of {STAGES}")
        return out

    def _given(self, stage: str, path: Path) -> dict:
        from mixline.train.actor import LoadedPolicy
        lp = LoadedPolicy(path)
        if lp.task != f"coffee/{stage}":
            raise ConfigError(f"stage_policies: {path} was trained on {lp.task}, not coffee/{stage}")
        return {"given": str(path), "iterations": lp.iteration, "env_steps": lp.env_steps, "stop": "given"}

    # -- the recipe -------------------------------------------------------------------------
    def run(self) -> dict:
        r, out = self.r, self.out
        self._banks: dict[str, Path] = {}
        self._heldout: dict[str, Path] = {}  # held-out start states of stages 2 and 3 (their evaluations)
        given = self.given_policies()
        seeds = r.seeds()
        self.log(f"seeds: {seeds}")
        train_dirs = {s: given.get(s, out / "train" / s) for s in STAGES}
        for k, stage in enumerate(STAGES):
            if stage in given:
                self.step(f"{k + 1}_train_{stage}", lambda s=stage: self._given(s, given[s]))
            else:
                banks = ([f"env.state_bank={self._banks[stage]}", f"run.eval_bank={self._heldout[stage]}"]
                         if stage in self._banks else [])
                res = self.step(f"{k + 1}_train_{stage}",
                                lambda s=stage, b=banks: self._train_stage(s, train_dirs[s], b))
                train_dirs[stage] = Path(res.get("run_dir", train_dirs[stage]))  # the attempt that was selected
            if stage not in given:  # the stage's own figure: 256 fresh episodes on a seed no step used
                self.step(f"{k + 1}_eval_{stage}",
                          lambda s=stage: self._eval_stage(s, train_dirs[s], seeds["stage_eval"]))
            if k + 1 < len(STAGES) and STAGES[k + 1] not in given:  # the next stage is trained: its banks
                nxt = STAGES[k + 1]
                bank = out / "banks" / f"{nxt}_start.npz"
                held = out / "banks" / f"{nxt}_heldout.npz"
                res = self.step(f"{k + 1}_bank_for_{nxt}", lambda s=stage, b=bank: self._bank(
                    s, train_dirs[s], b, seeds["bank"], seeds["expert_bank"]))
                hres = self.step(f"{k + 1}_heldout_bank_for_{nxt}", lambda s=stage, b=held: self._bank(
                    s, train_dirs[s], b, seeds["heldout_bank"], seeds["expert_bank"] + 1))
                self._banks[nxt], self._heldout[nxt] = Path(res["path"]), Path(hres["path"])
        dataset = out / "dataset"
        env_sets = {**({"episode_length": r.eval_episode_length} if r.eval_episode_length else {})}
        self.step("4_collect", lambda: collect_dataset(CollectSpec(
            source=r.collect_source, policies={s: str(train_dirs[s]) for s in STAGES},
            expert_fraction=r.expert_fraction, episodes=r.collect_episodes, num_envs=r.num_envs,
            seed=seeds["collect"], out=str(dataset), overwrite=True, quiet=True,
            env={**env_sets, **({"observe_stage": True} if r.observe_stage else {})},
            command="mixline " + " ".join(sys.argv[1:]))).to_dict())
        for algo in r.offline_algos:
            run_dir = out / "offline" / algo
            spec = (OfflineSpec(run_dir=str(run_dir), resume=True, quiet=True)
                    if (run_dir / "checkpoints" / "latest.pt").exists() else
                    OfflineSpec(dataset=str(dataset), algo=algo, preset=r.offline_preset, run_dir=str(run_dir),
                                sets=(f"run.seed={seeds['offline']}", *r.offline_sets), quiet=True))
            self.step(f"5_offline_{algo}", lambda sp=spec, d=run_dir: _resumable(
                learn_offline(sp), f"offline learning in {d}"))
        if r.baseline:
            budget = sum(a["env_steps"] for k, s in enumerate(STAGES)  # every attempt of every stage
                         for a in self.results[f"{k + 1}_train_{s}"].get("attempts",
                                                                          [self.results[f"{k + 1}_train_{s}"]]))
            from mixline.train.config import make_config
            full = make_config("coffee/full", r.train_preset)
            iters = max(1, math.ceil(budget / (full.run.num_envs * full.ppo.horizon)))
            self.step("6_train_ppo_full", lambda: {**self._train(
                "coffee/full", out / "train" / "full_ppo", [f"run.max_iterations={iters}"]),
                "env_step_budget": budget})
        evals = {algo: out / "offline" / algo for algo in r.offline_algos}
        if r.baseline:
            evals["ppo_full"] = out / "train" / "full_ppo"
        for name, path in evals.items():
            self.step(f"7_eval_{name}", lambda p=path: evaluate(EvalSpec(
                str(p), task="coffee/full", episodes=r.eval_episodes, num_envs=r.num_envs, seed=seeds["eval"],
                env=env_sets, quiet=True)).to_dict())
        self.step("7_eval_chain", lambda: self._eval_chain(train_dirs))
        if r.video:
            self.step("8_video", self._video)
        from mixline.report.run_report import write_report, write_report_json
        report = write_report(self)
        report_json = write_report_json(self)
        return {"out": str(out), "report": str(report), "report_json": str(report_json), "steps": sorted(self.results)}

    def _eval_chain(self, train_dirs: dict) -> dict:
        """(c) the stage policies chained with oracle switching on coffee/full."""
        import torch

        from mixline.data.collect import StageChain
        from mixline.envs.registry import make_env
        from mixline.evaluation import run_episodes, summarize
        from mixline.train.actor import LoadedPolicy
        torch.set_num_threads(1)
        loaded = {s: LoadedPolicy(train_dirs[s]) for s in STAGES}
        env_kw = {k: v for k, v in loaded["grasp_lift"].env.items() if k not in STAGE_ONLY_KEYS}
        if self.r.eval_episode_length:
            env_kw["episode_length"] = self.r.eval_episode_length
        seed = self.r.seeds()["eval"]
        env = make_env("coffee/full", num_envs=self.r.num_envs, seed=seed, terminate_on_success=True, **env_kw)
        try:
            chain = StageChain(env, [loaded[s].actor(env) for s in STAGES])
            res = summarize(run_episodes(env, chain, self.r.eval_episodes), "full")
        finally:
            env.close()
        return {**res, "seed": seed, "policies": {s: str(p) for s, p in train_dirs.items()}}

    def _video(self) -> dict:
        """The first offline-RL policy of the recipe (not BC) on one whole-task episode."""
        algo = next((a for a in self.r.offline_algos if a not in IMITATION), self.r.offline_algos[0])
        path = self.out / f"whole_task_{algo}.mp4"
        n = self.r.eval_episode_length
        try:
            evaluate(EvalSpec(str(self.out / "offline" / algo), task="coffee/full", episodes=1, num_envs=1,
                              seed=self.r.seeds()["eval"], video=str(path), quiet=True,
                              env={"episode_length": n} if n else {}))
        except Exception as e:  # no offscreen GL on this machine: the report says so
            return {"video": None, "error": f"{type(e).__name__}: {e}"}
        return {"video": str(path)}

"""Replace checkpoints/ with the policies of one finished `mixline run` folder: each stage's selected
policy (policy_checkpoint.pt, config.json) with its final evaluation (eval.json) and, for insert and
stir, the held-out and training start banks beside it; the whole-task policy is the run's offline
learner ALGO (its slim policy_checkpoint.pt). Each folder gets a README.md with the figures, the
command that reproduces them and the commit that produced them.

    python tools/ship_checkpoints.py runs/recipe-seed1 --algo iql [--out checkpoints]
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

STAGES = ("grasp_lift", "insert", "stir")


def _figure(e: dict) -> str:
    lo, hi = e["success_ci95"]
    fails = ", ".join(f"{v} {k}" for k, v in e.get("failures", {}).items()) or "none"
    return (f"{e['successes']}/{e['episodes']} = {100 * e['success_rate']:.1f}% (95% Wilson interval "
            f"{100 * lo:.1f}–{100 * hi:.1f}%) on seed {e['seed']}; failures: {fails}; mean length "
            f"{e['mean_episode_length']:.1f} steps")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--algo", default="iql")
    ap.add_argument("--out", type=Path, default=Path("checkpoints"))
    args = ap.parse_args()
    run, out = args.run, args.out
    report = json.loads((run / "report.json").read_text())
    steps = {p.stem: json.loads(p.read_text()) for p in (run / "steps").glob("*.json")}
    command = " ".join(["mixline", *report["provenance"]["argv"][1:]])
    # run folders in the step results are relative to where the recipe ran: check them all first
    needed = [Path(steps[f"{k + 1}_train_{s}"]["run_dir"]) / "policy_checkpoint.pt" for k, s in enumerate(STAGES)]
    needed.append(run / "offline" / args.algo / "policy_checkpoint.pt")
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise SystemExit(f"ship_checkpoints: missing {missing} (run this from the folder the recipe ran in)")
    for k, s in enumerate(STAGES):
        train, final = steps[f"{k + 1}_train_{s}"], steps[f"{k + 1}_eval_{s}"]
        src = Path(train["run_dir"])
        dst = out / s
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        shutil.copy(src / "policy_checkpoint.pt", dst / "policy_checkpoint.pt")
        shutil.copy(src / "config.json", dst / "config.json")
        (dst / "eval.json").write_text(json.dumps(final, indent=1) + "\n")
        banks = ""
        if k:
            shutil.copy(run / "banks" / f"{s}_heldout.npz", dst / "start_states_eval.npz")
            shutil.copy(run / "banks" / f"{s}_start.npz", dst / "start_states_train.npz")
            b = steps[f"{k}_bank_for_{s}"]
            banks = (f"- Start states: `start_states_train.npz` ({b['policy_rows']} success end states of the "
                     f"{STAGES[k - 1]} policy on seed {b['seed']}), `start_states_eval.npz` (held-out: the same "
                     f"policy on seed {steps[f'{k}_heldout_bank_for_{s}']['seed']}); `mixline eval` finds the "
                     "held-out bank beside the checkpoint.\n")
        prov = json.loads((src / "provenance.json").read_text()) if (src / "provenance.json").is_file() else [{}]
        prov = prov[0] if isinstance(prov, list) else prov  # a resumed run lists every session's
        commit = train.get("step_commit") or prov.get("git_commit", "unknown")[:7]
        start = "a behaviour-cloned scripted expert (the cpu preset's warm start)" if train.get("warm_start") \
            else "a random policy"
        (dst / "README.md").write_text(
            f"# coffee/{s} stage policy (PPO)\n\n"
            f"- Final evaluation (`eval.json`, 256 episodes, a seed no training step used): {_figure(final)}.\n\n"
            f"      mixline eval checkpoints/{s}\n\n"
            f"- Trained by the recipe (`mixline run` in `{run}`, last invoked as `{command}`; stage {k + 1}; "
            f"PPO from {start}), {train['iterations']} "
            f"iterations, {train['env_steps']:,} env steps, {train['wall_clock_s']:.0f} s of training on dev-2c "
            f"(2 vCPUs); selected at iteration {train['selected_iteration']} by held-out success "
            f"{train['heldout_best']}; commit {commit}.\n"
            + banks +
            "- `config.json` is the full training config; `policy_checkpoint.pt` loads with "
            "`torch.load(weights_only=True)` (`mixline.train.actor.load_policy`).\n")
    algo = args.algo
    src = run / "offline" / algo
    dst = out / "whole_task"
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    shutil.copy(src / "policy_checkpoint.pt", dst / "policy_checkpoint.pt")
    shutil.copy(src / "config.json", dst / "config.json")
    final, learned, coll = steps[f"7_eval_{algo}"], steps[f"5_offline_{algo}"], steps["4_collect"]
    (dst / "eval.json").write_text(json.dumps(final, indent=1) + "\n")
    name = report["offline"][algo]["algorithm"]
    (dst / "README.md").write_text(
        f"# coffee/full whole-task policy ({name}, learned offline)\n\n"
        f"- Evaluation (`eval.json`, 256 whole-task episodes): {_figure(final)}.\n\n"
        f"      mixline eval checkpoints/whole_task --task coffee/full --episodes 256 --seed {final['seed']}\n\n"
        f"- Learned by the recipe `{command}`: {name}, {learned['updates']} updates, "
        f"{learned['wall_clock_s']:.0f} s on dev-2c, from the dataset of the three stage policies above chained "
        f"({coll['episodes']} episodes, {coll['transitions']:,} transitions, {100 * coll['success_rate']:.1f}% "
        f"successful); commit {learned.get('step_commit') or 'see the run provenance'}.\n"
        "- Observation: the 74 reference entries plus the stage worked on (`observe_stage`, 77 entries); the env "
        "config travels in the checkpoint. `policy_checkpoint.pt` is the slim checkpoint (actor, config, dataset "
        "metadata).\n")
    print(f"checkpoints from {run} (whole task: {algo}) -> {out}")


if __name__ == "__main__":
    main()

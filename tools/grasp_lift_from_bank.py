"""From which states along the scripted expert's episodes a coffee/grasp_lift policy can finish:
to tell whether a stuck arm fails at the approach, the grasp or the lift.

    python tools/grasp_lift_from_bank.py RUN_DIR_OR_CHECKPOINT [--envs 64] [--episodes 512] [--seed 7]

Every episode starts from a state of the run's start bank (the states along expert episodes that
`mixline train` built, env.state_bank); the policy acts as `mixline eval` runs it (deterministic,
the wait rule as trained). Each start is put in a bin by where each arm is at that moment (its
TCP's distance to its grasp site; holding; lifted), and per arm and bin the script prints how many
episodes started there and in how many that arm reached its sub-goal (object lifted and held),
with the task's success and the episodes that ended in a failure. First it prints the bank's own
make-up by the same bins.
"""
from __future__ import annotations

import argparse
import dataclasses

import torch

BINS = ("far > 6 cm", "2-6 cm", "< 2 cm", "holding", "lifted")


def start_bins(st, lift_height: float) -> torch.Tensor:
    """(N, 2 arms) index into BINS of each arm's situation."""
    from mixline.control.banks import NEAR_GRASP
    d = st.grip_distance
    b = torch.where(d > NEAR_GRASP, 0, torch.where(d > 0.02, 1, 2))
    b = torch.where(st.held, 3, b)
    return torch.where(st.held & (st.obj_height >= lift_height), 4, b)


def print_composition(cfg) -> None:
    """The bank's own states, per arm and bin."""
    from mixline.data.state_bank import StateBank
    from mixline.train.runner import make_train_env
    bank = StateBank.load(cfg.env["state_bank"])
    probe = make_train_env(cfg, num_envs=len(bank), seed=0)
    probe.set_physics_state(range(len(bank)), bank.states)
    bins = start_bins(probe.task.state(), probe.task.cfg.lift_height)
    probe.close()
    print(f"bank: {len(bank)} states ({bank.info.get('source', '?')}); by bin: " + "; ".join(
        f"{name} arm " + ", ".join(f"{BINS[k]} {int((bins[:, arm] == k).sum())}" for k in range(len(BINS)))
        for arm, name in enumerate(("spoon", "cup"))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    from mixline.train.actor import LoadedPolicy
    from mixline.train.runner import make_train_env

    lp = LoadedPolicy(args.checkpoint)
    if not lp.cfg.env.get("state_bank"):
        raise SystemExit(f"{args.checkpoint}: its run has no start bank (env.state_bank)")
    cfg = dataclasses.replace(lp.cfg, env={**lp.cfg.env, "state_bank_fraction": 1.0})
    print_composition(cfg)
    env = make_train_env(cfg, num_envs=args.envs, seed=args.seed)
    actor = lp.actor(env)
    lift = env.task.cfg.lift_height
    env.reset()
    n = args.envs
    bins = start_bins(env.task.state(), lift)
    reached = torch.zeros(n, 2, dtype=torch.bool)
    starts = torch.zeros(2, len(BINS), dtype=torch.long)
    hits = torch.zeros(2, len(BINS), dtype=torch.long)
    success = torch.zeros(2, len(BINS), dtype=torch.long)
    failed = torch.zeros(2, len(BINS), dtype=torch.long)
    ended = 0
    while ended < args.episodes:
        env.step(actor.act())
        info = env.last_info
        done = info["done"]
        reached |= info["subgoal"]  # flags of the step's own state, before the auto-reset
        for arm in range(2):
            for k in range(len(BINS)):
                m = done & (bins[:, arm] == k)
                starts[arm, k] += int(m.sum())
                hits[arm, k] += int((m & reached[:, arm]).sum())
                success[arm, k] += int((m & info["success"]).sum())
                failed[arm, k] += int((m & info["failure"]).sum())
        ended += int(done.sum())
        if bool(done.any()):  # the auto-reset put new bank states in these envs
            bins = torch.where(done[:, None], start_bins(env.task.state(), lift), bins)
            reached &= ~done[:, None]
    for arm, name in enumerate(("spoon", "cup")):
        print(f"{name} arm, by where it starts: " + "; ".join(
            f"{BINS[k]}: {int(hits[arm, k])}/{int(starts[arm, k])} reached its sub-goal "
            f"(task success {int(success[arm, k])}, failed {int(failed[arm, k])})"
            for k in range(len(BINS)) if starts[arm, k]))


if __name__ == "__main__":
    main()

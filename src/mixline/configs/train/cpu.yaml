# Tuned for a 2-core CPU (measured: docs/notebook/2026-12-17-and-before.md). 64 envs keep both physics threads busy;
# a 32-step horizon gives an update every ~0.5 s; 4 minibatches x 5 epochs. The env's scoring and
# the PPO loss and rollout policy are compiled (torch.compile, ~30 s once per run): 0.51 -> 0.41 s
# per iteration in an interleaved A/B (docs/notebook/2026-12-18.md), same learning within float32
# rounding (tests/test_ppo.py).
coffee_env: &coffee_env {gripper: auto, truncate_on_success: true, compiled: true}  # coffee tasks' env keys
defaults:
  run: {num_envs: 64, max_iterations: 20000, max_minutes: 88, checkpoint_every: 25, stop_success: 0.95}
  ppo: {horizon: 32, epochs: 5, minibatches: 4, shared: false, actor_per_arm: true, init_log_std: -1.0, lr_schedule: fixed, lr: 3.0e-4,
        compile: true}
tasks:
  coffee/grasp_lift:
    # Per-arm credit, the grasp_pose term, lift weight 10 and the auto gripper's latch (auto_hold):
    # docs/training.md and docs/notebook/2026-12-17-and-before.md (runs table).
    # Wait training here is the in-episode rule (an arm holding its lifted object keeps still until
    # the other has lifted its own); sequential arm phases cost the 90-minute budget twice over.
    # Half the episodes start from states along scripted-expert episodes (built by `mixline train`,
    # every state of the final approach, every 4th of the rest): from the home pose alone the cup
    # arm learned no lift in any of 8 runs of 2.2-2.6M steps since 2026-12-16 (it settles 5-6 cm
    # beside the cup). With the bank stage 1 was solved in 1 of 3 seeds, with the dense approach
    # in 2 of 3 (within 3.4M steps; docs/notebook/2026-12-17-and-before.md). Success rates and the
    # stop rule count home starts only.
    # The policy is selected, and the run stopped, by a held-out evaluation (64 home starts on a seed
    # of its own every 100 iterations (~50 s of training; an evaluation of time-outs costs ~7 s), 95%
    # twice in a row), not by the rolling training success.
    # PPO starts from behaviour cloning of the scripted expert (512 episodes, noise 0.3 on the
    # actions it sends, clean labels: train/warm_start.py). From a random policy, the joint-limited
    # Panda's stage 1 had no held-out success in its first 2.7M env steps and 18.8% at best after
    # 3.9M (seed 1); cloning alone gives 58/64 and PPO from it 64/64 after 100 iterations
    # (docs/notebook/2026-12-18.md).
    run: {eval_every: 100, eval_episodes: 64, eval_target: 0.95, eval_consecutive: 2}
    # CQL+PPO (--algo ppo_cql; PPO ignores these keys): D = the warm start's expert states, τ = −0.25.
    # At τ = 0 the gap E_ρV − E_DV averaged −0.13 (−0.51 to +0.17) over 250 iterations, the constraint
    # bound in 14% of minibatch steps and α′ fell from 1.36 to 0.12 (seed 100; docs/results/cqlppo-gap/):
    # a target below the natural gap keeps it binding (docs/notebook/2026-12-23.md).
    ppo: {credit: per_arm, lr_schedule: adaptive, lr: 1.0e-4, cql_dataset: demonstrations, cql_target: -0.25}
    env: {<<: *coffee_env, w_grasp_pose: 4.0, w_lift: 10.0, auto_hold: true, state_bank_fraction: 0.5}
    # The hold rule (`wait.hold`), no locking. From this warm start the paper's lock schedule
    # (`--set wait.schedule=paper`), the hold rule and neither all reached 96.9-100% on seeds 31-33
    # (Welch p >= 0.56); the hold rule reached 90% held-out first (docs/results/wait-ablation-warm.json)
    wait: {phases: []}
    # The critic learns alone for the first 30 iterations, and the learning rate follows the KL
    # (target 0.008): with an untrained critic and the fixed rate (KL 0.03-0.05 per update) PPO took
    # the clone apart on seed 1 (held-out 3% at iteration 100).
    warm_start: {episodes: 512, noise: 0.3, critic_iterations: 30}
  # Stages 2 and 3 keep their objects in hand (the latch) and give each arm its own credit; they
  # are selected and stopped on held-out start states (run.eval_bank: the recipe builds it from the
  # previous stage's policy on a seed of its own; `mixline train --bank-from expert` from the expert).
  # Stages 2 and 3 still start PPO from a random policy. Their clones alone solve the held-out starts
  # (insert 64/64 with noise 0.1 and successes_only), but PPO from them learned to hover the spoon at
  # the cup's entry point (insert_approach 0.5 -> 2.2 per step, depth flat) and fell to 3% held-out
  # by iteration 200 (docs/notebook/2026-12-18.md): the reward, not the start, needs fixing first.
  # 20 minutes each: seed 1 solved insert in 7 and stir in 5; seed 2's insert hovered at the cup's
  # entry point with 0 held-out successes for 700 iterations (17 min). A stage that learned nothing
  # in its budget is retried by the recipe from a random policy with a fresh seed.
  coffee/insert: &later_stage
    run: {eval_every: 100, eval_episodes: 64, eval_target: 0.95, eval_consecutive: 2, max_minutes: 20}
    ppo: {credit: per_arm}
    env: {<<: *coffee_env, auto_hold: true}
    wait: {phases: []}
  coffee/stir: *later_stage
  # The whole task with stage 1's env settings, so (d) learns the same task the chained stage
  # policies, the dataset and the offline policies are evaluated on.
  coffee/full:
    ppo: {credit: per_arm}
    env: {<<: *coffee_env, w_grasp_pose: 4.0, w_lift: 10.0, auto_hold: true}
    wait: {phases: []}
  # Gymnasium locomotion (issue 7): 1M env steps = 489 iterations of 64 x 32
  # (measured: docs/notebook/2026-12-17-and-before.md).
  locomotion/humanoid: &locomotion
    run: {max_iterations: 489, max_minutes: 0, stop_success: 0}
    ppo: {init_log_std: 0.0, epochs: 10, minibatches: 8, reward_scale: 0.1}
    wait: {phases: []}
  # Ant pays 0.5·|a|² per step against a healthy reward of 1: with the initial std of 1 the control
  # cost alone (~2 per step) outweighs staying alive, so ending an episode early pays (return 111-144
  # at 1M steps, 2 seeds); with std e^-1 the cost starts at ~0.5 and the ant walks
  # (docs/notebook/2026-12-17-and-before.md).
  locomotion/ant:
    <<: *locomotion
    ppo: {init_log_std: -1.0, epochs: 10, minibatches: 8, reward_scale: 0.1}

# Tuned for a 2-core CPU (measured: docs/RESULTS.md). 64 envs keep both physics threads busy;
# a 32-step horizon gives an update every ~0.5 s; 4 minibatches x 5 epochs.
defaults:
  run: {num_envs: 64, max_iterations: 20000, max_minutes: 88, checkpoint_every: 25, stop_success: 0.95}
  ppo: {horizon: 32, epochs: 5, minibatches: 4, shared: false, actor_per_arm: true, init_log_std: -1.0, lr_schedule: fixed, lr: 3.0e-4}
  env: {gripper: auto, truncate_on_success: true}
tasks:
  coffee/grasp_lift:
    # Per-arm credit and the grasp_pose term: docs/training.md and docs/RESULTS.md (runs table).
    # Wait training here is the in-episode rule (an arm holding its lifted object keeps still until
    # the other has lifted its own); sequential arm phases cost the 90-minute budget twice over.
    ppo: {credit: per_arm}
    env: {w_grasp_pose: 4.0}
    wait: {phases: []}
  coffee/insert: {wait: {phases: []}}
  coffee/stir: {wait: {phases: []}}
  coffee/full: {wait: {phases: []}}

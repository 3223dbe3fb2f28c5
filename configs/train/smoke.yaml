# Seconds-long runs for tests and a first look: few envs, short rollouts, small network.
defaults:
  run: {num_envs: 8, max_iterations: 5, checkpoint_every: 5, success_window: 20}
  ppo: {hidden: [64, 64], horizon: 16, epochs: 2, minibatches: 2}
  env: {gripper: auto, truncate_on_success: true, num_threads: 1}
  wait:
    phases:
      - {name: spoon, learn: [spoon_arm], advance_success: 0.8, max_iterations: 2}
      - {name: both, learn: [spoon_arm, cup_arm]}
tasks:
  coffee/insert: {wait: {phases: []}}
  coffee/stir: {wait: {phases: []}}
  coffee/full: {wait: {phases: []}}

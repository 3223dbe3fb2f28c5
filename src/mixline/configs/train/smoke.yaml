# Seconds-long runs for tests and a first look: few envs, short rollouts, small network.
coffee_env: &coffee_env {gripper: auto, truncate_on_success: true, num_threads: 1}  # coffee tasks' env keys
defaults:
  run: {num_envs: 8, max_iterations: 5, checkpoint_every: 5, success_window: 20}
  ppo: {hidden: [64, 64], horizon: 16, epochs: 2, minibatches: 2}
  wait:
    phases:
      - {name: spoon, learn: [spoon_arm], advance_success: 0.8, max_iterations: 2}
      - {name: both, learn: [spoon_arm, cup_arm]}
tasks:
  coffee/grasp_lift: {env: *coffee_env}
  coffee/insert: {env: *coffee_env, wait: {phases: []}}
  coffee/stir: {env: *coffee_env, wait: {phases: []}}
  coffee/full: {env: *coffee_env, wait: {phases: []}}
  locomotion/ant: {wait: {phases: []}}
  locomotion/humanoid: {wait: {phases: []}}

# Thousands of envs on one GPU (MuJoCo Warp backend: pip install "mixline[gpu]"): reference-sized batches.
coffee_env: &coffee_env {gripper: auto, truncate_on_success: true}  # coffee tasks' env keys
defaults:
  run: {num_envs: 4096, max_iterations: 5000, checkpoint_every: 50, stop_success: 0.95, device: cuda}
  ppo: {horizon: 16, epochs: 8, minibatches: 8}
tasks:
  coffee/grasp_lift:
    env: *coffee_env
    wait:
      phases:
        - {name: spoon, learn: [spoon_arm], advance_success: 0.8, max_iterations: 300}
        - {name: cup, learn: [cup_arm], advance_success: 0.8, max_iterations: 300}
        - {name: both, learn: [spoon_arm, cup_arm]}
  coffee/insert: {env: *coffee_env, wait: {phases: []}}
  coffee/stir: {env: *coffee_env, wait: {phases: []}}
  coffee/full: {env: *coffee_env, wait: {phases: []}}

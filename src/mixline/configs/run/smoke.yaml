# The whole recipe in minutes on 2 cores, for tests: tiny budgets, short whole-task episodes.
train_preset: smoke
bank_episodes: 8
min_bank_rows: 4
collect_episodes: 8
num_envs: 8
offline_preset: smoke
eval_episodes: 8
eval_episode_length: 120
video: true
observe_stage: true  # the dataset records the stage worked on (docs/observation.md)

# The recipe on a 2-core CPU: each stage with the cpu training preset (<= 88 min each), 256-episode
# banks and evaluations, 512 whole-task episodes for the dataset (as measured), IQL and BC with the
# cpu offline preset (offline_algos: the recipe's default, mixline/workflows/recipe.py).
train_preset: cpu
bank_episodes: 256
collect_episodes: 512
num_envs: 64
offline_preset: cpu
eval_episodes: 256
observe_stage: true  # the dataset records the stage worked on (docs/observation.md)

# Reference scale (needs the GPU backend for the env counts of the gpu training preset).
train_preset: gpu
bank_episodes: 1024
collect_episodes: 4096
num_envs: 1024
offline_preset: gpu
eval_episodes: 1024
observe_stage: true  # the dataset records the stage worked on (docs/observation.md)

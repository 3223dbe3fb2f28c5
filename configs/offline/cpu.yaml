# 2 CPU cores (sizes measured: docs/RESULTS.md). The reference critics/actor [256,128,64] ELU with
# 10 sampled actions cost ~4 updates/s here (REFERENCE §3b); 4 sampled actions and a 256 batch keep
# the reference network while fitting an hour.
defaults:
  run: {updates: 20000, log_every: 100, checkpoint_every: 1000, max_minutes: 60}
  cql: {batch_size: 256, num_actions: 4, actor_lr: 1.0e-4, bc_steps: 2000}

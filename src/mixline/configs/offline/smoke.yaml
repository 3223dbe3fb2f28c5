# Seconds-long offline runs for tests: tiny networks, few updates.
defaults:
  run: {updates: 20, log_every: 5, checkpoint_every: 10}
  cql: {hidden: [32, 32], batch_size: 64, num_actions: 2}

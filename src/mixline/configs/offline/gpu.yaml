# Reference settings (REFERENCE §2): batch 1024, 10 random + 10 policy actions.
defaults:
  run: {updates: 200000, log_every: 1000, checkpoint_every: 10000}
  cql: {batch_size: 1024, num_actions: 10}

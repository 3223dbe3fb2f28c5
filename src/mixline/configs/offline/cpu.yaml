# 2 CPU cores (sizes measured: docs/notebook/2026-12-17-and-before.md).
# The reference critics/actor [256,128,64] ELU with
# 10 sampled actions cost ~4 updates/s here (REFERENCE §3b); 4 sampled actions and a 256 batch keep
# the reference network at 13-15 updates/s. On data from the near-deterministic stage policies:
# the deterministic backup (the sampled one drags Q down), a BC term after the warm start (without
# it, algo cql, the policy leaves the data: 0/64; the recipe's CQL+BC is algo cql_bc), a small initial temperature (α = 1 widened the policy at
# once), BC's measured learning rate 1e-3, and 24k updates (12k: 77%, 24k: 92%; docs/notebook/2026-12-17-and-before.md).
defaults:
  run: {updates: 24000, log_every: 100, checkpoint_every: 1000, max_minutes: 75}
  cql: {batch_size: 256, num_actions: 4, actor_lr: 1.0e-3, bc_steps: 2000, backup: mean, init_alpha: 0.01}
  # (cql_bc's BC weight is cql.bc_weight, default 1.0; algo cql has no BC term)
# Per algorithm, over the defaults (then --set over both).
algos:
  # CQL without a BC term, the best of 11 screens on recipe seed 2's chained data (151/256, seed 100;
  # docs/notebook/2026-12-23.md): the raw-Q logsumexp (importance sampling gives a narrow policy's
  # own samples no weight), a fixed weight 1, a 12k-update BC warm start at BC's rate with the spread
  # fitted on the log-std's columns only, then CQL's actor rate 3e-5. No screen kept the actor on the
  # data's actions (0.06-0.16 RMS off after the switch, where BC is at 0.04).
  cql:
    cql: {importance_sample: false, lagrange: false, min_q_weight: 1.0, bc_steps: 12000, bc_lr: 1.0e-3,
          actor_lr: 3.0e-5, warm_start_spread: head, compile: true, fused_optimizer: true}
  # CQL-AWR: CQL's critics with the conservative term on throughout (the raw-Q logsumexp at a fixed
  # weight 1, as `cql`), the actor by advantage-weighted regression on the data's actions from the
  # 2k-update warm start on, at IQL's cosine actor rate (auto). Why: on dataset (iii) CQL+BC's
  # critic (importance-sampled, Lagrange α′ down to 0.005) ranked the successful states far above
  # the failed ones (AUC 0.93-0.96) while its BC term copied the mixture; CQL's (this critic form)
  # inverted (0.11-0.38) once its actor had left the data, which its backups then followed. CQL-AWR's
  # actor stays on the data. Both critic forms screened: docs/notebook/2026-12-24.md.
  cql_awr:
    cql: {importance_sample: false, lagrange: false, min_q_weight: 1.0, warm_start_spread: head,
          compile: true, fused_optimizer: true}

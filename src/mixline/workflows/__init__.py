"""The things a user does, as functions with typed inputs and results: train a stage
(`training.train`), evaluate a policy (`evaluate.evaluate`), collect a dataset
(`collect.collect_dataset`), learn offline (`offline.learn_offline`), the whole recipe
(`recipe.Pipeline`) and the ablation (`ablation.run_ablation`).

The `mixline` commands parse arguments into these specs and print the results; the recipe and the
ablation call the functions directly. Every result has `to_dict()`, the JSON a command prints and a
recipe step stores. A run stopped by SIGINT/SIGTERM returns normally with `stop == "interrupted"`
(saved, resumable); bad input raises `ConfigError` with one line naming the problem.
"""

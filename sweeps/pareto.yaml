# Multi-objective search: adapt to the new style (pref_acc/target) without forgetting the original task
# (retention = pref_acc/original after / before). NSGA-II over rank, alpha and budget; the Pareto set is
# printed at the end, logged as pareto.csv on the parent run, and tagged flora.pareto=true on its runs.
name: pareto
description: FLoRA adaptation vs retention Pareto front over rank, alpha and budget (NSGA-II)
mode: offline
method: nsga2
seed: 0
metrics:
  - {name: pref_acc/target, goal: maximize}
  - {name: retention, goal: maximize}
parameters:
  method: {value: flora}
  adapter.rank: {type: int, low: 1, high: 32, log: true}
  adapter.alpha: {distribution: log_uniform_values, min: 1, max: 64}
  query.budget: {distribution: q_uniform, min: 25, max: 200, q: 25}
base:
  env: {name: walker-walk}
run_cap: 40
max_concurrency: 2
max_retries: 1

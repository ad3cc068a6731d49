# LoRA rank ablation (paper Fig. 6): r in {2, 8, 16, 32} at a fixed alpha of 16, as in the paper's code,
# where alpha stays 16 and the LoRA scale is 16 / r (docs/reference-notes.md, 'LoRA in FLoRA').
# Adaptation vs retention, 3 seeds.
name: rank-ablation
description: FLoRA rank ablation on walker-walk (paper Fig. 6), offline tier
mode: offline
method: grid
seed: 0
metrics:
  - {name: pref_acc/target, goal: maximize}
  - {name: retention, goal: maximize}
parameters:
  method: {value: flora}
  adapter.rank: {values: [2, 8, 16, 32]}
  adapter.alpha: {value: 16}
base:
  env: {name: walker-walk}
  query: {budget: 100, rounds: 5}
seeds: 3
max_concurrency: 2
max_retries: 1

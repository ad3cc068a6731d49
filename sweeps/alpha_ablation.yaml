# LoRA scale ablation: alpha/r in {0, 0.25, 0.5, 1} at r = 16.
# AdapterConfig needs alpha > 0, so the sweep trains at alpha in {4, 8, 16} (alpha/r = 0.25, 0.5, 1), and
# every trial also turns the "alpha dial" (eval.alphas: the trained adapter evaluated at these multiples
# of its alpha without retraining). The dial logs dial/<metric> with step = scale in percent, so
# alpha/r = 0 (scale 0: the adapter switched off, i.e. psi0) appears in each run; psi0/* holds the same
# numbers. Read "trained at alpha/r = x" from params.adapter.alpha / 16, "scaled to" from the dial step.
name: alpha-ablation
description: FLoRA alpha/r ablation on walker-walk, offline tier (trained alpha x post-hoc dial)
mode: offline
method: grid
seed: 0
metrics:
  - {name: pref_acc/target, goal: maximize}
  - {name: retention, goal: maximize}
parameters:
  method: {value: flora}
  adapter.rank: {value: 16}
  adapter.alpha: {values: [4, 8, 16]}
  query.budget: {values: [50, 200]}
base:
  env: {name: walker-walk}
  eval: {alphas: [0, 0.25, 0.5, 1]}
seeds: 3
max_concurrency: 2

# Two styles on one ψ0, composed by weight (flora.compose; README, 'Several styles on one ψ0'). Offline
# walker-walk on the paper authors' ψ0 (bundled as authors/walker): one LoRA adapter for walker/height and one
# for walker/upright, each trained once per seed on 100 labels of its own style's teacher (original + style),
# then evaluated at every weight pair below without retraining (a weight point is only an evaluation: the
# trained adapters come from the flora cache). The baseline (compose.train: summed) is one adapter trained on
# the summed style walker/height+walker/upright with the same 200 labels in all; weights mean nothing to it,
# so its grid points collapse into one computation per seed (flora.reused_from).
#
# Every trial reports, besides the standard metrics on the summed target (pref_acc/target, retention,
# style_gain), by_style/<style>/pref_acc_target and by_style/<style>/style_gain for each style alone.
# About 8 minutes on 2 cores from an empty cache (bank, 6 adapter trainings, 3 baselines, 18 evaluations;
# 7 min 49 s measured on a 2-core AMD EPYC, one run).
# ψ0 itself (weights 0, 0) is not a grid point: every trial carries ψ0's metrics as its psi0 row.
name: multi_style
description: walker height + upright adapters composed by weight vs one adapter on the summed style, 3 seeds
mode: offline
method: grid
seed: 0
seeds: [0, 1, 2]
metric: {name: pref_acc/target, goal: maximize}
parameters:
  compose.train: {values: [separate, summed]}
  compose.weights: {values: ["1,0", "0,1", "0.5,0.5", "1,0.5", "0.5,1", "1,1"]}
base:
  env: {name: walker-walk}
  compose: {styles: "walker/height,walker/upright"}
  adapter: {rank: 16, alpha: 16}
  bank: {steps: 10000}
  psi0: {path: authors/walker, queries: 200}
  query: {budget: 100, rounds: 5}
  eval: {pairs: 1000, epic_transitions: 512, epic_action_samples: 8}
resources: {learner_cpus: 0.6, cpus_per_env_worker: 0.1, oracle_cpus: 0.1, coordinator_cpus: 0.1}
max_concurrency: 2
max_retries: 1

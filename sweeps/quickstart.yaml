# The README's main job (`flora demo`): offline walker-walk, the five methods x LoRA rank {4, 16} (alpha 16)
# x preference budgets {50, 100}. Sized to finish in about 5 minutes on a 2-core laptop-class CPU after
# install, bank build included (it is cached for every later trial and sweep); sweeps/alpha_ablation.yaml
# and sweeps/rank_ablation.yaml search alpha and rank properly.
#
# 20 grid points, 14 distinct computations: rank means nothing to the three full-fine-tune methods
# (finetune, surf, cotrain), so their duplicate grid points reuse the first result (tagged
# flora.reused_from in MLflow) instead of running again.
#
# ψ0 is the paper authors' walker reward (bundled as authors/walker): it orders 0.84 of the quickstart bank's
# held-out original-reward pairs (chance 0.5), so retention has something to measure, and no ψ0 pretraining
# is needed on the way to the demo's table. Co-training's D_orig for it is psi0.queries original-reward labels of
# the bank, built once and cached (they are ψ0's labels, not the trial's budget).
# The sizes below are quickstart-small (10 epochs per round; SURF with an iteration factor of 10 instead of
# its authors' 1000, mu = 1 and 2 unlabelled pairs per label): a demo of the machinery, not a fair SURF.
# sweeps/budget.yaml and sweeps/rank_ablation.yaml use the defaults.
name: quickstart
description: Five methods x LoRA rank {4, 16} x budgets {50, 100} on walker-walk, offline tier
mode: offline
method: grid
seed: 0
metric: {name: pref_acc/target, goal: maximize}
parameters:
  method: {values: [flora, finetune, surf, flora+surf, cotrain]}
  adapter.rank: {values: [4, 16]}
  query.budget: {values: [50, 100]}
base:
  env: {name: walker-walk}
  adapter: {alpha: 16}
  bank: {steps: 10000}
  psi0: {path: authors/walker, queries: 200}
  reward: {epochs: 10}
  scheme: {surf: {iter_factor: 10, unlabelled_ratio: 2, mu: 1.0}}
  query: {rounds: 5}
  eval: {pairs: 500, epic_transitions: 256, epic_action_samples: 8}
# Two trials side by side under Ray on a 2-CPU machine: each trial asks for 0.9 logical CPUs (its torch runs
# single-threaded, resources.learner_threads = 1); the env worker only matters for the one-off bank build.
resources: {learner_cpus: 0.6, cpus_per_env_worker: 0.1, oracle_cpus: 0.1, coordinator_cpus: 0.1}
max_concurrency: 2
max_retries: 1

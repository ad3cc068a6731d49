# The paper's main table: every method x 6 tasks x 2 budgets x 5 seeds, online (SAC on the adapted
# reward). Cluster-sized: 60 trials x 5 seeds = 300 RL runs of ~1 GPU-hour each (algorithms.md §10).
# psi0.path is empty, so each task's ψ0 is pretrained once with PEBBLE on its own reward (0.5M steps,
# 1000 labels, as B-Pref's walker runs) and cached for every method, budget and seed; on walker you may
# pass the authors' checkpoint instead: --set psi0.path=../shared/checkpoints/reference-walker.
name: paper-table
description: All methods x 6 tasks x budgets {50, 100} x 5 seeds, online tier (cluster)
mode: online
method: grid
seed: 0
metrics:
  - {name: eval/style_return, goal: maximize}
  - {name: eval/original_return, goal: maximize}
parameters:
  method: {values: [flora, finetune, surf, flora+surf, cotrain]}
  env.name: {values: [walker-walk, cheetah-run, quadruped-walk, button-press, button-press-wall, drawer-close]}
  query.budget: {values: [50, 100]}
base:
  agent: {preset: paper}
  psi0: {queries: 1000, online_steps: 500000}
  query: {rounds: 10}
  online: {steps: 1000000}
seeds: [0, 1, 2, 3, 4]
max_concurrency: 16
max_retries: 2
resources: {env_workers: 4, cpus_per_env_worker: 1, learner_cpus: 2, learner_gpus: 0.5, oracle_cpus: 0.5}
storage: ${FLORA_OPTUNA_STORAGE:-sqlite:///.flora/optuna.db}
tracking_uri: ${MLFLOW_TRACKING_URI:-sqlite:///mlflow.db}

# The online study on cheetah-run, CPU-sized, the twin of online_walker_cpu.yaml: FLoRA vs full fine-tuning of a
# ψ0 that PEBBLE pretrains here on cheetah's own reward, adapting to the cheetah/rootz style (the paper's cheetah
# style column is negative at rootz's scale; README, style evidence) with the paper's higher cheetah budget of 50
# labels, 3 seeds each, on SAC + PEBBLE.
#
#   flora sweep run sweeps/online_cheetah_cpu.yaml
#
# Sizes (the paper runs 1M steps): ψ0 from 500 original-reward labels over a 24k-step PEBBLE run (cached, shared by
# every trial); each trial 24k env steps: 1k random + 3k state-entropy steps, then 10 feedback rounds of 5 labels
# every 1.8k steps (the paper's 10 % of the budget per round over the first 85 % of the run), SAC's CPU preset.
name: online-cheetah-cpu
description: flora vs finetune on cheetah-run -> cheetah/rootz, budget 50, 3 seeds, online (SAC + PEBBLE), CPU-sized
mode: online
method: grid
seed: 0
metrics:
  - {name: eval/style_return, goal: maximize}
  - {name: eval/original_return, goal: maximize}
parameters:
  method: {values: [flora, finetune]}
base:
  env: {name: cheetah-run, style: cheetah/rootz}
  psi0: {queries: 500, online_steps: 24000}
  adapter: {rank: 16, alpha: 16}
  query: {budget: 50, rounds: 10, selector: disagreement}
  agent: {preset: cpu}
  online: {steps: 24000, seed_steps: 1000, unsup_steps: 3000, feedback_every: 1800, eval_every: 4000,
           eval_episodes: 5}
seeds: [0, 1, 2]
max_concurrency: 2
max_retries: 1
resources: {coordinator_cpus: 0.6, learner_cpus: 0.2, oracle_cpus: 0.05, cpus_per_env_worker: 0.1, learner_threads: 1}

# Preference budget: how many style labels each method needs (docs/reference-notes.md, 'Paper and benchmark budgets').
name: budget
description: All five methods x preference budgets on walker-walk, offline tier
mode: offline
method: grid
seed: 0
metric: {name: pref_acc/target, goal: maximize}
parameters:
  method: {values: [flora, finetune, surf, flora+surf, cotrain]}
  query.budget: {values: [10, 25, 50, 100]}
base:
  env: {name: walker-walk}
  query: {rounds: 5}
seeds: 3
max_concurrency: 2
max_retries: 1

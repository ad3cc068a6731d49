# expect: method
# W&B's Bayesian search: Optuna's equivalent is the GP sampler
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
method: bayes

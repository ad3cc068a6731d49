# expect: parameters.adapter.rank.probabilities
# W&B: weighted categorical sampling
name: bad
method: random
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8], probabilities: [0.9, 0.1]}

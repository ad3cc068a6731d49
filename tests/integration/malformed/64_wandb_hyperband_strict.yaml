# expect: early_terminate.strict
# W&B's strict hyperband
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
early_terminate: {type: hyperband, min_iter: 10, strict: true, metric: reward/train_acc}

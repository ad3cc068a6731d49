# expect: early_terminate.metric
# a misspelled per-round metric would never prune anything
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
early_terminate: {type: median, metric: reward/train_accc, goal: maximize}

# expect: early_terminate.s
# W&B's hyperband bracket count
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
early_terminate: {type: hyperband, min_iter: 10, s: 2, metric: reward/train_acc}

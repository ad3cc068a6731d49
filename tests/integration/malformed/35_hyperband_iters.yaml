# expect: early_terminate.max_iter
name: bad
metric: {name: pref_acc/target, goal: maximize}
early_terminate: {type: hyperband, metric: reward/train_acc, min_iter: 50, max_iter: 20}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

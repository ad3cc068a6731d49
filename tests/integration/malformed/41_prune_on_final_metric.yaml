# expect: early_terminate.metric
name: bad
metric: {name: pref_acc/target, goal: maximize}
early_terminate: {type: median}
run_cap: 4
parameters:
  adapter.rank: {values: [2, 8]}

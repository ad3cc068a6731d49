# expect: early_terminate.type
name: bad
metric: {name: pref_acc/target, goal: maximize}
early_terminate: {type: asha}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

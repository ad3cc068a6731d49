# expect: early_terminate
name: bad
metrics:
  - {name: pref_acc/target, goal: maximize}
  - {name: retention, goal: maximize}
early_terminate: {type: median}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

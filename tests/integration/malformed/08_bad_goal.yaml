# expect: metrics[1].goal
name: bad
metrics:
  - {name: pref_acc/target, goal: maximize}
  - {name: retention, goal: maximise}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

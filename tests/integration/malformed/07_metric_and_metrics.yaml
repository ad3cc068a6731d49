# expect: metric: give exactly one
name: bad
metric: {name: pref_acc/target, goal: maximize}
metrics: [{name: retention, goal: maximize}]
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

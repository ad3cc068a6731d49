# expect: run_cap
name: bad
method: tpe
metric: {name: pref_acc/target, goal: maximize}
parameters:
  adapter.rank: {values: [2, 8]}

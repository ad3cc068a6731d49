# expect: run_cap
name: bad
method: grid
metric: {name: pref_acc/target, goal: maximize}
run_cap: 5
parameters:
  adapter.rank: {values: [2, 8]}

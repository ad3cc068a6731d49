# expect: parameters.adapter.rank.min
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {type: int, low: 2, high: 32, min: 1}

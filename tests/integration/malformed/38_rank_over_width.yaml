# expect: parameters.adapter.rank.high
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {type: int, low: 1, high: 512, log: true}

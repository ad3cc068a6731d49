# expect: parameters.adapter.rankk
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rankk: {values: [2, 8]}

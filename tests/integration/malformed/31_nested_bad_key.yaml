# expect: parameters.adapter.parameters.rank.valuez
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter:
    parameters:
      rank: {valuez: [2, 8]}

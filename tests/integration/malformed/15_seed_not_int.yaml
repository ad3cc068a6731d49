# expect: seeds[1]
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
seeds: [0, one, 2]
parameters:
  adapter.rank: {values: [2, 8]}

# expect: seeds
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
seeds: 0
parameters:
  adapter.rank: {values: [2, 8]}

# expect: seeds
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
seeds: 3
parameters:
  seed: {values: [0, 1]}

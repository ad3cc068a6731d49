# expect: metric.target
# W&B: finish the sweep once a run reaches the target
name: bad
metric: {name: pref_acc/target, goal: maximize, target: 0.9}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

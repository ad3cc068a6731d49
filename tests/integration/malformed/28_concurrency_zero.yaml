# expect: max_concurrency
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
max_concurrency: 0
parameters:
  adapter.rank: {values: [2, 8]}

# expect: metric.goal
name: bad
metric: {name: pref_acc/target}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

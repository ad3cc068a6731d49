# expect: resources.env_workers
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
resources: {env_workers: 0}
parameters:
  adapter.rank: {values: [2, 8]}

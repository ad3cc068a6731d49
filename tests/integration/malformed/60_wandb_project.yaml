# expect: project
# W&B: where runs are logged; flora logs to MLflow
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
project: styles

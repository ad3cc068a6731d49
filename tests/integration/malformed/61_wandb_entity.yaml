# expect: entity
# W&B: the team that owns the project
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
entity: kth-rpl

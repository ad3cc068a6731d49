# expect: base.query.budgett
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
base:
  query: {budgett: 50}
parameters:
  adapter.rank: {values: [2, 8]}

# expect: parameters.query.budget.min
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  query.budget: {distribution: int_uniform, min: 0, max: 100}

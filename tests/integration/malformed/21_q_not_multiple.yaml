# expect: parameters.query.budget.q
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  query.budget: {distribution: q_uniform, min: 50, max: 220, q: 50}

# expect: parameters.query.rounds
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  query.budget: {values: [10, 100]}
  query.rounds: {values: [5, 20]}

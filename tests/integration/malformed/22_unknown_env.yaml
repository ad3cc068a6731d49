# expect: parameters.env.name.values[1]
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  env.name: {values: [walker-walk, walker-run]}

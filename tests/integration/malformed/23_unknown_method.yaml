# expect: parameters.method.values[1]
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  method: {values: [flora, flora2]}

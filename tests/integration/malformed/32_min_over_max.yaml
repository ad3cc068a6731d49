# expect: parameters.adapter.alpha.max
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.alpha: {distribution: log_uniform_values, min: 64, max: 1}

# expect: parameters.adapter.alpha.distribution
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.alpha: {distribution: log_uniform, min: 0, max: 4}

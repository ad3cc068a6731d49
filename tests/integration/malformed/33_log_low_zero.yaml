# expect: parameters.adapter.alpha.low
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.alpha: {type: float, low: 0.0, high: 64.0, log: true}

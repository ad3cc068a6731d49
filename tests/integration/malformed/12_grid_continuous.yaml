# expect: parameters.adapter.alpha
name: bad
method: grid
metric: {name: pref_acc/target, goal: maximize}
parameters:
  adapter.rank: {values: [2, 8]}
  adapter.alpha: {distribution: uniform, min: 1.0, max: 32.0}

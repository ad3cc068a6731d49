# expect: parameters.eval.alphas.values[0]
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  eval.alphas: {values: [[0, 1], [0.5]]}

# expect: base.adapter.alpha
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
base:
  adapter: {alpha: 0}
parameters:
  adapter.rank: {values: [2, 8]}

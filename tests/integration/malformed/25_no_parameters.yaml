# expect: parameters
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2

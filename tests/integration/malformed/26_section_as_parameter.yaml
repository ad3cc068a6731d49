# expect: parameters.adapter
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter: {values: [lora, full]}

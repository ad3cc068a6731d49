# expect: metric.name
name: bad
metric: {name: eval/accuracy, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

# expect: metric.name
name: bad
mode: offline
metric: {name: eval/style_return, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}

# expect: command
# W&B: the command line of each run
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
command: [${env}, python, ${program}]

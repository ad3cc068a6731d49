# expect: program
# W&B: the script each run executes; flora runs its own trials
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
parameters:
  adapter.rank: {values: [2, 8]}
program: train.py

# expect: storage
name: bad
metric: {name: pref_acc/target, goal: maximize}
run_cap: 2
storage: ${FLORA_TEST_SURELY_UNSET_VAR}
parameters:
  adapter.rank: {values: [2, 8]}

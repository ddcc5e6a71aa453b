# issue 52, item 4: MADDPG under the thesis code's full semantics on reference and spread tau 5, seeds 3-5 (beside
# code_full.yml's seeds 0-2, whose final models were not kept), their final models kept for the Q-value errors
zoo_args: [--eval-episodes, "50", -params, "thesis_code_compat:True"]
groups:
  - {tasks: [reference, spread], algos: [maddpg], seeds: [3, 4, 5], other_act_tau: [5], skip_no_noise: true}

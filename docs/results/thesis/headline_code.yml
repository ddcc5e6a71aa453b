# issue 52, item 2: Rec-MADDPG under the thesis code's full semantics (thesis_code_compat: True), action noise tau 5
zoo_args: [--eval-episodes, "50", -params, "thesis_code_compat:True"]
groups:
  - {tasks: [reference], algos: [rec_maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true}
  - {tasks: [spread], algos: [rec_maddpg], seeds: [2], other_act_tau: [5], skip_no_noise: true}

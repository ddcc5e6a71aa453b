# issue 38, 3b: the thesis code's semantics, algorithm and tasks
zoo_args: [--eval-episodes, "50", -params, "thesis_code_compat:True"]
groups:
  - {tasks: [spread], algos: [maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true}
  - {tasks: [reference], algos: [maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true}
  - {tasks: [spread], algos: [rec_maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true}

# issue 52, item 3: which of the thesis code's items take MADDPG to ~0% on reference under action noise tau 5.
# From the thesis text's semantics, one group of the code's items at a time (docs/deviations.md):
# (a) the tasks, (b) the action-noise layout and redraw, (c) the other algorithm items, (d) all but the tasks
zoo_args: [--eval-episodes, "50"]
groups:
  - {tasks: [reference], algos: [maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true,
     thesis_code_compat: [[tasks], [noise], [algorithm], [noise, algorithm]]}
  # the group that takes MADDPG to ~0% on reference, on spread too
  - {tasks: [spread], algos: [maddpg], seeds: [0, 1, 2], other_act_tau: [5], skip_no_noise: true,
     thesis_code_compat: [[noise]]}

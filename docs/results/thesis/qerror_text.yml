# issue 52, item 4: MADDPG under the thesis text's semantics (the default) on reference tau 5, new seeds 6-8,
# their final models kept for the Q-value errors
zoo_args: [--eval-episodes, "50"]
groups:
  - {tasks: [reference], algos: [maddpg], seeds: [6, 7, 8], other_act_tau: [5], skip_no_noise: true}

# issue 38, 3a: MADDPG on the thesis code's tasks (the algorithm as the thesis text has it)
zoo_args: [--eval-episodes, "50", --env-kwargs, "thesis_code:True"]
groups:
  - {tasks: [spread], algos: [maddpg], seeds: [0, 1, 2]}
  - {tasks: [spread], algos: [maddpg], seeds: [0, 1, 2], other_obs_sigma: [0.6], skip_no_noise: true}

# The thesis campaign (issue 21): its decisive cells at the thesis settings, 1.5M env steps, 3 seeds, in the
# order of what they decide. Run, resume and report with benchmarks/campaign.py (it calls sb3_marl.zoo.sweep).
# The agent models run eagerly, as the campaign's first runs did (code 0cf2f4b, before the compiled rounds): main's
# eager path gives their numbers bit for bit (docs/results/thesis/README.md); the compiled one only to float rounding.
zoo_args: [--eval-episodes, "50", -params, "compile_agent_models:False"]
groups:
  # 1. the main obs-noise finding: Rec-MADDPG better at sigma 0.5-0.6, MADDPG better at >= 0.8 (Table B.1)
  - {tasks: [speaker_listener], algos: [maddpg, rec_maddpg], seeds: [0, 1, 2], other_obs_sigma: [0.6, 1.0], skip_no_noise: true}
  # 2. spread without noise
  - {tasks: [spread], algos: [maddpg, rec_maddpg], seeds: [0, 1, 2]}
  # 3. spread under obs noise 0.6 and action noise 5
  - {tasks: [spread], algos: [maddpg, rec_maddpg], seeds: [0, 1, 2], other_obs_sigma: [0.6], other_act_tau: [5], skip_no_noise: true}
  # 4. as compute allows
  - {tasks: [speaker_listener], algos: [maddpg, rec_maddpg], seeds: [0, 1, 2], other_act_tau: [11], skip_no_noise: true}
  - {tasks: [reference], algos: [maddpg, rec_maddpg], seeds: [0, 1, 2], other_obs_sigma: [0.6], skip_no_noise: true}
  # 5. part 2 (issue 39): seeds 3-5 where three seeds agreed only in direction; MADDPG first (minutes a run)
  - {tasks: [speaker_listener], algos: [maddpg], seeds: [3, 4, 5], other_obs_sigma: [0.6, 1.0], skip_no_noise: true}
  - {tasks: [speaker_listener], algos: [rec_maddpg], seeds: [3, 4, 5], other_obs_sigma: [0.6, 1.0], skip_no_noise: true}
  - {tasks: [reference], algos: [maddpg, rec_maddpg], seeds: [3, 4, 5], other_act_tau: [5], skip_no_noise: true}

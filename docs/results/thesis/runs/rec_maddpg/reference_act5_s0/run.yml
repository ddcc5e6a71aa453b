algo: rec_maddpg
finished: true
seed: 0
task: reference

algo: maddpg
finished: true
seed: 1
task: reference

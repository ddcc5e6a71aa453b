algo: maddpg
finished: true
seed: 2
task: reference

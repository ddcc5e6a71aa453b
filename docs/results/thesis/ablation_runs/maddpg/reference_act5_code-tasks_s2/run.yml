algo: maddpg
label: maddpg
task: reference
gym_packages: []
seed: 2
hyperparams:
  n_timesteps: 1500000
  policy: MlpPolicy
  n_envs: 32
  learning_rate: 0.001
  critic_learning_rate: 0.01
  gamma: 0.95
  tau: 0.01
  batch_size: 1024
  buffer_size: 1000000
  train_freq: 100
  gradient_steps: 1
  gumbel_temperature: 1.0
  actor_logit_reg: 0.001
  max_grad_norm: 0.5
  use_agent_models: true
  model_learning_rate: 0.0001
  model_gradient_steps: 20
  model_batch_size: 64
  model_window: 5000
  model_entropy_coef: 0.001
  policy_kwargs:
    net_arch:
    - 64
    - 64
    activation_fn: nn.ReLU
  thesis_code_compat:
  - tasks
  other_act_tau: 5.0
  compile_agent_models: true
env_kwargs:
  thesis_code: true
eval_freq: 1000
eval_episodes: 50
save_freq: 100000
tensorboard_dir: tensorboard/reference/MADDPG_reference_act5_code-tasks_s2
tensorboard_root: tensorboard
trained_agent: null
trained_agent_overrides: {}
device: cpu
backend: auto
run_name_given: true
keep_buffers: 2
save_replay_buffer: false
finished: true
total_timesteps: 1500000
device_used: cpu
n_updates: 14745

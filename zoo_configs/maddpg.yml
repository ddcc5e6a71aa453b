# MADDPG hyperparameters per task (thesis §4.1). The thesis ran both algorithms with agent models.
# Every key is a MADDPG constructor argument, plus n_timesteps, policy, n_envs, env_kwargs, policy_kwargs.
# n_envs changes nothing in the update-to-data ratio (one update round per train_freq env steps).
speaker_listener: &thesis
  n_timesteps: 1500000
  policy: MlpPolicy
  n_envs: 32  # batched simulator: 32 copies cost about what 8 did; learning does not depend on it (README)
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
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.ReLU)"

reference:
  <<: *thesis

spread:
  <<: *thesis

# Mixed and competitive mpe2 tasks (the thesis's future work): each agent learns from its own reward (general-sum),
# the reports give each team's return. The thesis's settings, with agent models as for the thesis tasks; mpe2 1.1
# names simple_tag "_v3", 1.2 "_v4" (both keys: the installed one is used).
simple_adversary_v3:
  <<: *thesis

simple_tag_v3:
  <<: *thesis

simple_tag_v4:
  <<: *thesis

simple_push_v3:
  <<: *thesis

# Any other task (e.g. the mpe2 originals): Lowe's MADDPG, no agent models.
default:
  <<: *thesis
  use_agent_models: false

n_timesteps: 1500000
policy: MlpPolicy
n_envs: 32
policy_kwargs:
  net_arch:
  - 64
  - 64
  activation_fn: nn.ReLU
learning_rate: 0.001
critic_learning_rate: 0.01
buffer_size: 1000000
learning_starts: 25600
batch_size: 1024
tau: 0.01
gamma: 0.95
train_freq: 100
gradient_steps: 1
gumbel_temperature: 1.0
actor_logit_reg: 0.001
max_grad_norm: 0.5
critic_inputs: joint
other_obs_sigma: 0.0
other_act_tau: 5.0
use_agent_models: true
model_learning_rate: 0.0001
model_gradient_steps: 20
model_batch_size: 64
model_window: 5000
model_entropy_coef: 0.001
thesis_code_compat:
- redraw_noise
- whole_action_noise
max_episode_steps: 25
fast_cpu: true
compile_agent_models: true
stats_window_size: 100

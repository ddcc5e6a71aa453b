"""The multi-agent policy ("policy wrapper"): per agent an actor, a centralized critic, their targets, and
(optionally) models of the other agents' policies, with one optimizer per role.

One Adam over the parameters of all agents is exactly one Adam per agent (Adam is element-wise and every
agent uses the same learning rate); stepping it once updates all agents simultaneously, each from a loss that
read the parameters as they were before this round.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_marl.common.agents import BOX, AgentSpec
from sb3_marl.common.distributions import gumbel_softmax_split, softmax_split

CRITIC_INPUTS = ("joint", "local")


def mlp(
    input_dim: int, output_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU
) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers += [nn.Linear(last, width), activation_fn()]
        last = width
    layers.append(nn.Linear(last, output_dim))
    return nn.Sequential(*layers)


class MultiAgentPolicy(BasePolicy):
    """Actors, centralized critics (MLP here; subclasses replace :meth:`make_critic`), targets and agent models.

    :param observation_space: the Dict observation space of the adapter
    :param action_space: the flat joint action Box
    :param lr_schedule: actor learning rate schedule
    :param agent_spec: the agents (set by the algorithm)
    :param critic_lr: critic learning rate
    :param model_lr: agent-model learning rate
    :param net_arch: hidden layers of actors, critics and agent models (thesis: 64, 64)
    :param critic_inputs: ``"joint"`` (MADDPG: all observations and actions) or ``"local"`` (independent DDPG)
    :param use_agent_models: keep a model of every other agent's policy, for every agent
    :param gumbel_temperature: temperature of the exploration samples
    :param box_noise_std: Gaussian exploration std of Box agents, as a fraction of the half range
    :param activation_fn: activation of the hidden layers
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        agent_spec: AgentSpec | None = None,
        critic_lr: float = 1e-2,
        model_lr: float = 1e-4,
        net_arch: list[int] | None = None,
        critic_inputs: str = "joint",
        use_agent_models: bool = False,
        gumbel_temperature: float = 1.0,
        box_noise_std: float = 0.1,
        activation_fn: type[nn.Module] = nn.ReLU,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=th.optim.Adam,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=False,
        )
        if agent_spec is None:
            raise ValueError("MultiAgentPolicy needs the agent_spec of the environment")
        if critic_inputs not in CRITIC_INPUTS:
            raise ValueError(f"critic_inputs must be one of {CRITIC_INPUTS}, got {critic_inputs!r}")
        self.agent_spec = agent_spec
        self.net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.critic_inputs = critic_inputs
        self.use_agent_models = use_agent_models
        self.gumbel_temperature = gumbel_temperature
        self.box_noise_std = box_noise_std
        self.critic_lr = critic_lr
        self.model_lr = model_lr
        spec = agent_spec
        self.obs_slices = spec.obs_slices()
        self.act_slices = spec.action_slices()
        for i in range(spec.n_agents):
            if spec.action_kinds[i] == BOX:
                low = th.as_tensor(spec.action_low[i], dtype=th.float32)
                high = th.as_tensor(spec.action_high[i], dtype=th.float32)
                self.register_buffer(f"_box_low_{i}", low)
                self.register_buffer(f"_box_high_{i}", high)
        self._build(lr_schedule)

    # -- construction ----------------------------------------------------------------------------------
    def make_actor(self, i: int) -> nn.Module:
        return mlp(self.agent_spec.obs_dims[i], self.agent_spec.action_dims[i], self.net_arch, self.activation_fn)

    def critic_input_dim(self, i: int) -> int:
        spec = self.agent_spec
        if self.critic_inputs == "local":
            return spec.obs_dims[i] + spec.action_dims[i]
        return spec.joint_obs_dim + spec.joint_action_dim

    def make_critic(self, i: int) -> nn.Module:
        return mlp(self.critic_input_dim(i), 1, self.net_arch, self.activation_fn)

    def _build(self, lr_schedule: Schedule) -> None:
        n = self.agent_spec.n_agents
        self.actors = nn.ModuleList([self.make_actor(i) for i in range(n)])
        self.actors_target = nn.ModuleList([self.make_actor(i) for i in range(n)])
        self.critics = nn.ModuleList([self.make_critic(i) for i in range(n)])
        self.critics_target = nn.ModuleList([self.make_critic(i) for i in range(n)])
        self.actors_target.load_state_dict(self.actors.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actors_target.requires_grad_(False)
        self.critics_target.requires_grad_(False)
        # foreach Adam: one fused step over the many small tensors of all agents.
        kwargs = {"foreach": True, **(self.optimizer_kwargs or {})}
        self.actor_optimizer = self.optimizer_class(self.actors.parameters(), lr=lr_schedule(1), **kwargs)
        self.critic_optimizer = self.optimizer_class(self.critics.parameters(), lr=self.critic_lr, **kwargs)
        # agent_models[f"{i}_{j}"]: agent i's model of agent j's policy (same net as agent j's actor).
        self.agent_models = nn.ModuleDict(
            {f"{i}_{j}": self.make_actor(j) for i in range(n) for j in range(n) if i != j}
            if self.use_agent_models
            else {}
        )
        self.model_optimizer = (
            self.optimizer_class(self.agent_models.parameters(), lr=self.model_lr, **kwargs)
            if self.use_agent_models and len(self.agent_models) > 0
            else None
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            agent_spec=self.agent_spec,
            critic_lr=self.critic_lr,
            model_lr=self.model_lr,
            net_arch=self.net_arch,
            critic_inputs=self.critic_inputs,
            use_agent_models=self.use_agent_models,
            gumbel_temperature=self.gumbel_temperature,
            box_noise_std=self.box_noise_std,
            activation_fn=self.activation_fn,
        )
        return data

    # -- actions -----------------------------------------------------------------------------------------
    def agent_model(self, i: int, j: int) -> nn.Module:
        return self.agent_models[f"{i}_{j}"]

    def box_action(self, i: int, raw: th.Tensor) -> th.Tensor:
        low, high = getattr(self, f"_box_low_{i}"), getattr(self, f"_box_high_{i}")
        return low + (th.tanh(raw) + 1.0) * 0.5 * (high - low)

    def to_action(self, i: int, logits: th.Tensor, explore: bool = False) -> th.Tensor:
        """Agent ``i``'s action from its network output: softmax per sub-space (deterministic) or a
        Gumbel-Softmax sample (exploration); Box agents: tanh scaled to the bounds, plus Gaussian noise."""
        spec = self.agent_spec
        if spec.action_kinds[i] == BOX:
            action = self.box_action(i, logits)
            if explore:
                low, high = getattr(self, f"_box_low_{i}"), getattr(self, f"_box_high_{i}")
                noise = th.randn_like(action) * self.box_noise_std * 0.5 * (high - low)
                action = th.max(th.min(action + noise, high), low)
            return action
        if explore:
            return gumbel_softmax_split(logits, spec.action_splits[i], self.gumbel_temperature)
        return softmax_split(logits, spec.action_splits[i])

    def joint_obs_tensor(self, obs: PyTorchObs) -> th.Tensor:
        if isinstance(obs, dict):
            return th.cat([obs[name].float() for name in self.agent_spec.names], dim=-1)
        return obs.float()

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        joint = self.joint_obs_tensor(observation)
        parts = [
            self.to_action(i, self.actors[i](joint[..., self.obs_slices[i]]), explore=not deterministic)
            for i in range(self.agent_spec.n_agents)
        ]
        return th.cat(parts, dim=-1)

    # -- critic inputs ----------------------------------------------------------------------------------
    def critic_input(self, i: int, joint_obs: th.Tensor, joint_actions: th.Tensor) -> th.Tensor:
        """Q_i's input from agent i's view: all observations and actions, or only its own (``local``)."""
        if self.critic_inputs == "local":
            return th.cat([joint_obs[..., self.obs_slices[i]], joint_actions[..., self.act_slices[i]]], dim=-1)
        return th.cat([joint_obs, joint_actions], dim=-1)

    def set_training_mode(self, mode: bool) -> None:
        # Called at every env step by predict(): recursing through the modules only when the mode changes
        # keeps that off the hot path.
        if getattr(self, "_training_mode", None) is not mode:
            self.train(mode)
            self._training_mode = mode

    def explore(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Exploration actions for a batch of numpy observations (the collect loop's fast path)."""
        with th.no_grad():
            obs = {name: th.as_tensor(observation[name], device=self.device) for name in self.agent_spec.names}
            return self._predict(obs, deterministic=False).cpu().numpy()

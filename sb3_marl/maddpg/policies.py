"""MADDPG's policy: per agent an actor ``mu_i(o_i)``, a centralized critic ``Q_i(o_1..o_n, a_1..a_n)`` (MLPs,
thesis §4.1: 64-64, ReLU), their targets and (optionally) models of the other agents' policies, with one optimizer
per role. Rec-MADDPG's policy replaces the critics (:mod:`sb3_marl.rec_maddpg.policies`).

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

from sb3_marl.common.distributions import gumbel_softmax_split, softmax_split
from sb3_marl.common.simplex import SegmentedSimplex
from sb3_marl.common.stacked import StackedMember, StackedMLP
from sb3_marl.envs.agents import BOX, AgentSpec

#: what each agent's critic reads: ``joint`` (MADDPG: every agent's observation and action, the others' through
#: the observation model), ``observations`` (every agent's observation, only its own action: no other agent's action
#: is observed, the thesis's future work) or ``local`` (its own observation and action: independent DDPG)
CRITIC_INPUTS = ("joint", "observations", "local")


def _slice_index(slices: list[slice], width: int, pad: int) -> th.Tensor:
    """``(members, width)``: the entries of each member's slice, then ``pad`` (the zero column) up to ``width``."""
    rows = []
    for sl in slices:
        row = list(range(sl.start, sl.stop))
        rows.append(row + [pad] * (width - len(row)))
    return th.tensor(rows, dtype=th.long)


def _slice_mask(slices: list[slice], dim: int) -> th.Tensor:
    mask = th.zeros(len(slices), dim)
    for i, sl in enumerate(slices):
        mask[i, sl] = 1.0
    return mask


def _valid_mask(dims: tuple[int, ...], width: int) -> th.Tensor:
    return (th.arange(width).unsqueeze(0) < th.tensor(dims).unsqueeze(1)).float()


def _gather_last(x: th.Tensor, index: th.Tensor) -> th.Tensor:
    """``x`` ``(G, ..., D)``, ``index`` ``(G, W)`` with entries in ``[0, D]`` (``D``: zero) -> ``(G, ..., W)``."""
    padded = th.cat([x, x.new_zeros((*x.shape[:-1], 1))], dim=-1)
    shape = (index.shape[0], *([1] * (x.dim() - 2)), index.shape[1])
    return th.gather(padded, -1, index.reshape(shape).expand(*x.shape[:-1], index.shape[1]))


class MADDPGPolicy(BasePolicy):
    """Actors, centralized critics (MLP here; subclasses replace :meth:`make_critic`), targets and agent models.

    :param observation_space: the Dict observation space of the adapter
    :param action_space: the flat joint action Box
    :param lr_schedule: actor learning rate schedule
    :param agent_spec: the agents (set by the algorithm)
    :param critic_lr: critic learning rate
    :param model_lr: agent-model learning rate
    :param net_arch: hidden layers of actors, critics and agent models (thesis: 64, 64)
    :param critic_inputs: ``"joint"`` (MADDPG: all observations and actions), ``"observations"`` (all observations,
        the agent's own action only) or ``"local"`` (independent DDPG)
    :param use_agent_models: keep a model of every other agent's policy, for every agent
    :param gumbel_temperature: temperature of the exploration samples
    :param box_noise_std: Gaussian exploration std of Box agents, as a fraction of the half range
    :param activation_fn: activation of the hidden layers
    """

    #: whether the actors act on their history (Rec-MADDPG's ``recurrent_actor``); MLP actors here
    recurrent_actor: bool = False
    #: whether the agent models read the modelled agent's history (Rec-MADDPG's ``recurrent_agent_models``)
    recurrent_agent_models: bool = False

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
            raise ValueError(f"{type(self).__name__} needs the agent_spec of the environment")
        if critic_inputs not in CRITIC_INPUTS:
            raise ValueError(f"critic_inputs must be one of {CRITIC_INPUTS}, got {critic_inputs!r}")
        self.agent_spec = agent_spec
        self.net_arch = [64, 64] if net_arch is None else list(net_arch)
        if not all(isinstance(width, int) and not isinstance(width, bool) and width > 0 for width in self.net_arch):
            raise ValueError(f"net_arch must be a list of positive layer widths, e.g. [64, 64]; got {net_arch!r}")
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
    def critic_input_dim(self, i: int) -> int:
        spec = self.agent_spec
        obs = spec.obs_dims[i] if self.critic_inputs == "local" else spec.joint_obs_dim
        actions = spec.joint_action_dim if self.critic_inputs == "joint" else spec.action_dims[i]
        return obs + actions

    def make_actors(self) -> StackedMLP:
        """All agents' actors as one stacked network (member i: ``o_i -> logits of a_i``)."""
        spec = self.agent_spec
        return StackedMLP(spec.obs_dims, spec.action_dims, self.net_arch, self.activation_fn)

    def make_agent_models(self) -> nn.Module:
        """Every agent model (i, j) of :attr:`model_pairs` as one stacked network, the net of agent j's actor:
        i's view of ``o_j`` -> logits of ``a_j`` (thesis §2.3.5)."""
        spec = self.agent_spec
        obs, actions = (
            [spec.obs_dims[j] for _, j in self.model_pairs],
            [spec.action_dims[j] for _, j in self.model_pairs],
        )
        return StackedMLP(obs, actions, self.net_arch, self.activation_fn)

    def make_critics(self) -> nn.Module:
        """All agents' critics: one stacked MLP (member i: agent i's view of ``(o, a) -> Q_i``)."""
        n = self.agent_spec.n_agents
        return StackedMLP([self.critic_input_dim(i) for i in range(n)], [1] * n, self.net_arch, self.activation_fn)

    def _build(self, lr_schedule: Schedule) -> None:
        spec = self.agent_spec
        n = spec.n_agents
        self.actors = self.make_actors()
        self.actors_target = self.make_actors()
        self.critics = self.make_critics()
        self.critics_target = self.make_critics()
        self.actors_target.load_state_dict(self.actors.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actors_target.requires_grad_(False)
        self.critics_target.requires_grad_(False)
        # One step over the few stacked tensors of all agents: fused Adam (one kernel, docs/performance.md) unless
        # the user picks foreach or another optimizer.
        kwargs = dict(self.optimizer_kwargs or {})
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW) and "foreach" not in kwargs:
            kwargs.setdefault("fused", True)
        self.actor_optimizer = self.optimizer_class(self.actors.parameters(), lr=lr_schedule(1), **kwargs)
        self.critic_optimizer = self.optimizer_class(self.critics.parameters(), lr=self.critic_lr, **kwargs)
        #: (i, j): agent i's model of agent j's policy (same net as agent j's actor), member k of agent_models
        self.model_pairs: tuple[tuple[int, int], ...] = tuple(
            (i, j) for i in range(n) for j in range(n) if i != j and self.use_agent_models
        )
        self.agent_models = self.make_agent_models() if self.model_pairs else None
        self.model_optimizer = (
            self.optimizer_class(self.agent_models.parameters(), lr=self.model_lr, **kwargs)
            if self.agent_models is not None
            else None
        )
        # Index tables of the batched paths: which joint-vector entries feed which stacked member.
        obs_max, act_max = max(spec.obs_dims), max(spec.action_dims)
        self._obs_max = obs_max
        self.all_simplex = all(kind != BOX for kind in spec.action_kinds)
        self.action_layout = SegmentedSimplex(spec.action_splits, act_max)
        self.register_buffer("_own_index", th.arange(n))
        # (the observation index tables are no longer read, see own_obs; they stay buffers so that saved models load)
        self.register_buffer("_own_obs_index", _slice_index(self.obs_slices, obs_max, spec.joint_obs_dim))
        self.register_buffer("_own_act_mask", _slice_mask(self.act_slices, spec.joint_action_dim))
        self.register_buffer("_logit_valid", _valid_mask(spec.action_dims, act_max))
        if self.model_pairs:
            self.model_layout = SegmentedSimplex([spec.action_splits[j] for _, j in self.model_pairs], act_max)
            self.register_buffer("_model_view", th.tensor([i for i, _ in self.model_pairs], dtype=th.long))
            self.register_buffer("_model_agent", th.tensor([j for _, j in self.model_pairs], dtype=th.long))
            self.register_buffer(
                "_model_obs_index",
                _slice_index([self.obs_slices[j] for _, j in self.model_pairs], obs_max, spec.joint_obs_dim),
            )
            # entries of the concatenated model targets in the flattened (view, joint action) of a batch
            flat = [
                i * spec.joint_action_dim + k
                for i, j in self.model_pairs
                for k in range(self.act_slices[j].start, self.act_slices[j].stop)
            ]
            self.register_buffer("_model_target_index", th.tensor(flat, dtype=th.long))
        if self.critic_inputs != "joint":
            # the entries of (observations, actions) each critic reads, zero-padded to the widest (the name of the
            # buffer predates the observations mode: saved models keep loading)
            dims = [self.critic_input_dim(i) for i in range(n)]
            index = []
            for i in range(n):
                obs = self.obs_slices[i] if self.critic_inputs == "local" else slice(0, spec.joint_obs_dim)
                reads = list(range(obs.start, obs.stop))
                reads += [spec.joint_obs_dim + k for k in range(self.act_slices[i].start, self.act_slices[i].stop)]
                index.append(reads + [spec.joint_obs_dim + spec.joint_action_dim] * (max(dims) - len(reads)))
            self.register_buffer("_local_critic_index", th.tensor(index, dtype=th.long))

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
    def agent_model(self, i: int, j: int) -> StackedMember:
        """Agent i's model of agent j's policy."""
        if (i, j) not in self.model_pairs:
            raise KeyError(f"no model of agent {j} for agent {i} (use_agent_models={self.use_agent_models})")
        return self.agent_models[self.model_pairs.index((i, j))]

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

    def joint_actions(self, logits: th.Tensor, explore: bool = False) -> th.Tensor:
        """The joint action ``(..., joint_action_dim)`` from all agents' stacked logits ``(n, ..., act_max)``:
        one batched softmax (or Gumbel-Softmax sample) over every sub-space of every agent."""
        if self.all_simplex:
            layout = self.action_layout.to(logits.device)
            if explore:
                return layout.gumbel_softmax(logits, self.gumbel_temperature)
            return layout.softmax(logits)
        dims = self.agent_spec.action_dims
        return th.cat([self.to_action(i, logits[i, ..., : dims[i]], explore) for i in range(len(dims))], dim=-1)

    def actor_logits(self, obs_views: th.Tensor) -> th.Tensor:
        """Every agent's actor on its own observations in its view ``(n, ..., joint_obs)``, with gradient:
        ``mu_i(o_i)`` as logits ``(n, ..., act_max)``."""
        return self.actors(self.own_obs(obs_views))

    def target_actor_logits(
        self, obs_views: th.Tensor, next_obs_views: th.Tensor, every_view: bool = False
    ) -> th.Tensor:
        """The target actors' logits at the next observations (no gradient): ``mu'_i(o'_i)`` ``(n, ..., act_max)``,
        or with ``every_view`` ``mu'_j`` on every agent i's view of ``o'_j`` ``(n_j, n_i, ..., act_max)``.

        :param obs_views: the observations before (what recurrent actors read first; MLP actors do not)
        :param next_obs_views: the next observations in each agent's view ``(n, ..., joint_obs)``
        """
        select = self.all_views_obs if every_view else self.own_obs
        return self.actors_target(select(next_obs_views))

    def view_logits(self, own_logits: th.Tensor, model_logits: th.Tensor) -> th.Tensor:
        """Agent j's logits in every agent i's view ``(n_j, n_i, ..., act_max)``: agent i's own (``own_logits``
        ``(n, ..., act_max)``) where ``j == i``, agent i's model of j (``model_logits`` ``(pairs, ..., act_max)``, in
        :attr:`model_pairs` order) elsewhere."""
        logits = own_logits.new_empty((len(own_logits), *own_logits.shape))
        logits[self._own_index, self._own_index] = own_logits
        logits[self._model_agent, self._model_view] = model_logits
        return logits

    # The observation pickers copy slices (each agent's entries are one slice of the joint vector) rather than
    # gather by an index table: a gather along the last dimension is several times slower on the CPU, and the
    # whole round's time at 12 agents.
    def own_obs(self, obs_views: th.Tensor) -> th.Tensor:
        """Each agent's own observation from its view ``(n, ..., joint_obs)`` -> ``(n, ..., obs_max)`` (zero-padded),
        the actors' stacked input."""
        return th.stack([self._padded(obs_views[i, ..., sl]) for i, sl in enumerate(self.obs_slices)])

    def all_views_obs(self, obs_views: th.Tensor) -> th.Tensor:
        """Agent j's observation in every agent i's view: ``(n_i, ..., joint_obs)`` -> ``(n_j, n_i, ..., obs_max)``
        (the stacked input of the target actors for every view)."""
        return th.stack([self._padded(obs_views[..., sl]) for sl in self.obs_slices])

    def _padded(self, obs: th.Tensor) -> th.Tensor:
        """One agent's observation ``(..., obs_dim)`` zero-padded to the widest ``(..., obs_max)``."""
        return nn.functional.pad(obs, (0, self._obs_max - obs.shape[-1]))

    def model_obs(self, obs_views: th.Tensor) -> th.Tensor:
        """For every agent model (i, j): agent j's observation in agent i's view -> ``(pairs, ..., obs_max)``."""
        # each pair's slice alone: selecting the pairs' whole views first copies (pairs, ..., joint_obs), n times as
        # much (most of a round's time from about 6 agents)
        return th.stack([self._padded(obs_views[i, ..., self.obs_slices[j]]) for i, j in self.model_pairs])

    def model_next_logits(self, obs_views: th.Tensor, next_obs_views: th.Tensor) -> th.Tensor:
        """Every agent model's logits at the next observations (eq 2.28): i's model of j on i's view of ``o'_j``
        ``(pairs, ..., act_max)``; recurrent models read the episode's history first (Rec-MADDPG)."""
        return self.agent_models(self.model_obs(next_obs_views))

    def model_targets(self, act_views: th.Tensor) -> th.Tensor:
        """For every agent model (i, j), agent j's action in agent i's view, concatenated ``(..., sum dims)``."""
        flat = act_views.movedim(0, -2).reshape(*act_views.shape[1:-1], -1)
        return flat.index_select(-1, self._model_target_index)

    def with_own_actions(self, act_views: th.Tensor, own_actions: th.Tensor) -> th.Tensor:
        """Every view ``(n, ..., joint_action)`` with agent i's own entries replaced by ``own_actions`` (a joint
        action ``(..., joint_action)``): the input of the actor loss (eq 2.24 / 3.6)."""
        mask = self._own_act_mask.reshape(self._own_act_mask.shape[0], *([1] * (act_views.dim() - 2)), -1)
        return act_views * (1.0 - mask) + own_actions.unsqueeze(0) * mask

    def logit_sq_mean(self, logits: th.Tensor) -> th.Tensor:
        """``mean(logits^2)`` over each agent's own outputs ``(n, ..., 1)`` (the actor-loss regularizer)."""
        valid = self._logit_valid.reshape(logits.shape[0], *([1] * (logits.dim() - 2)), -1)
        dims = valid.sum(-1, keepdim=True)
        return (logits**2 * valid).sum(-1, keepdim=True) / dims

    def joint_obs_tensor(self, obs: PyTorchObs) -> th.Tensor:
        if isinstance(obs, dict):
            return th.cat([obs[name].float() for name in self.agent_spec.names], dim=-1)
        return obs.float()

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        joint = self.joint_obs_tensor(observation)
        stacked = self.own_obs(joint.unsqueeze(0).expand(self.agent_spec.n_agents, *joint.shape))
        return self.joint_actions(self.actors(stacked), explore=not deterministic)

    # -- critic inputs ----------------------------------------------------------------------------------
    def critic_inputs_all(self, obs_views: th.Tensor, act_views: th.Tensor) -> th.Tensor:
        """Every agent's critic input from its view: ``(n, ..., joint_obs)``, ``(n, ..., joint_action)`` ->
        ``(n, ..., in_max)``: all of it (``joint``), or the entries the mode reads, zero-padded where the agents'
        inputs differ in size (``observations``: the others' actions dropped; ``local``)."""
        joint = th.cat([obs_views, act_views], dim=-1)
        if self.critic_inputs == "joint":
            return joint
        return _gather_last(joint, self._local_critic_index)

    def critic_values(self, critic_inputs: th.Tensor) -> th.Tensor:
        """Every agent's ``Q_i`` of its inputs ``(n, ..., in_max)`` (:meth:`critic_inputs_all`) -> ``(n, ..., 1)``."""
        return self.critics(critic_inputs)

    def set_training_mode(self, mode: bool) -> None:
        # Called at every env step by predict(): recursing through the modules only when the mode changes
        # keeps that off the hot path.
        if getattr(self, "_training_mode", None) is not mode:
            self.train(mode)
            self._training_mode = mode

    def explore(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Exploration actions for a batch of numpy observations (the collect loop's fast path)."""
        spec = self.agent_spec
        # the actors' stacked, zero-padded input built in numpy: one tensor conversion per call
        first = np.asarray(observation[spec.names[0]])
        stacked = np.zeros((spec.n_agents, *first.shape[:-1], self.actors.in_max), dtype=np.float32)
        for i, name in enumerate(spec.names):
            stacked[i, ..., : spec.obs_dims[i]] = observation[name]
        with th.inference_mode():  # no autograd bookkeeping at all: the actions leave as numpy
            logits = self.actors(th.from_numpy(stacked).to(self.device))
            return self.joint_actions(logits, explore=True).cpu().numpy()


MlpPolicy = MADDPGPolicy

__all__ = ["CRITIC_INPUTS", "MADDPGPolicy", "MlpPolicy"]

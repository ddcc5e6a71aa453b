"""MADDPG (Lowe et al. 2017; thesis §2.3.4, Algorithm 2) as an SB3 off-policy algorithm.

One update round (:meth:`MADDPG.train`) updates every agent i from agent i's view of one batch (its view of the
others' observations and actions carries the observation model's noise, thesis §3.1):

- agent models (Algorithm 4, eq 2.27), when used: :mod:`sb3_marl.maddpg.agent_models`;
- critic (eq 2.25, 2.26/2.28): ``y_i = r_i + gamma (1 - d) Q'_i(o', a')``, ``a'`` from i's own target actor and,
  for the others, i's agent models (or their target actors), loss ``mean (Q_i(o, a) - y_i)^2``;
- actor (eq 2.24): ``-Q_i(o, a_-i, mu_i(o_i)) + reg * mean(logits_i^2)``;
- Polyak averaging of every target network.

The agents are members of stacked networks (:mod:`sb3_marl.common.stacked`), so each line runs for all agents at
once; ``tests/test_method.py`` checks every one against a plain per-agent loop. Where the thesis text and the thesis
code differ (sampling, update order, loss padding, ...), the model's ``semantics`` object decides
(:mod:`sb3_marl.maddpg.semantics`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from pettingzoo import ParallelEnv
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import FloatSchedule, polyak_update

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples, episodes_for_transitions
from sb3_marl.common.observation_model import OtherAgentsObservationModel, validate_noise
from sb3_marl.common.off_policy import MultiAgentOffPolicyAlgorithm, positive_float, positive_int
from sb3_marl.common.stacked import StackedMLP
from sb3_marl.common.utils import flush_denormals, keep_freed_memory
from sb3_marl.maddpg.agent_models import AgentModels
from sb3_marl.maddpg.policies import CRITIC_INPUTS, MADDPGPolicy, MlpPolicy
from sb3_marl.maddpg.semantics import ThesisSemantics


class MADDPG(AgentModels, MultiAgentOffPolicyAlgorithm):
    """Multi-Agent DDPG with Gumbel-Softmax actors, centralized critics, an observation model of the other
    agents (thesis §3.1) and optional models of their policies (thesis §2.3.5).

    :param policy: ``"MlpPolicy"`` (alias ``"Mlp"``) or a policy class
    :param env: a task name (the zoo's VecEnv, see ``n_envs``), a PettingZoo ParallelEnv (one env copy), a
        :class:`~sb3_marl.envs.MultiAgentEnv` or a VecEnv of them
    :param learning_rate: actors' Adam learning rate
    :param critic_learning_rate: critics' Adam learning rate (a number, or a schedule of the progress remaining)
    :param buffer_size: replay capacity in transitions
    :param learning_starts: env steps before the first update (default ``batch_size * 25``, openai/maddpg's rule)
    :param batch_size: transitions per update
    :param tau: Polyak rate of the target networks
    :param gamma: discount
    :param train_freq: env steps between two update rounds of all agents
    :param gradient_steps: updates per agent per round
    :param gumbel_temperature: temperature of the exploration samples
    :param actor_logit_reg: weight of ``mean(logits^2)`` in the actor loss
    :param max_grad_norm: gradient-norm clip of each network
    :param critic_inputs: ``"joint"`` (MADDPG), ``"observations"`` (every agent's observation and its own action: no
        other agent's action observed; without agent models and action noise, which need observed actions) or
        ``"local"`` (independent DDPG, the thesis's baseline)
    :param other_obs_sigma: std of the Gaussian on the other agents' observations (thesis §3.1)
    :param other_act_tau: Gumbel-Softmax temperature on the other agents' actions (``None``: exact)
    :param use_agent_models: learn models of the other agents' policies and use them in the targets (eq 2.28)
    :param model_learning_rate: agent models' Adam learning rate (a number, or a schedule of the progress remaining)
    :param model_gradient_steps: agent-model steps before every update
    :param model_batch_size: agent-model batch size
    :param model_window: agent models train on the most recent ``model_window`` transitions
    :param model_entropy_coef: entropy bonus of the agent-model loss (lambda of eq 2.27)
    :param thesis_code_compat: the thesis code's items instead of the thesis text's choices (docs/deviations.md):
        ``True`` all of them (its algorithm, its noise and, for a thesis task given by name, its tasks:
        ``thesis_code=True`` of the task), ``False`` none, or a name or list of names of items and groups
        (``["noise", "tasks"]``; :mod:`sb3_marl.common.thesis_code_items`)
    :param policy_kwargs: passed to the policy (``net_arch``, ``activation_fn``, ``box_noise_std``)
    :param max_episode_steps: the longest episode the env runs (the time axis of the episodic replay storage);
        default: the env's own limit (``max_cycles``, or a ``max_episode_steps`` attribute), required where it has none
    :param n_envs: env copies of a task name given as ``env`` (default 32, the zoo's: the same VecEnv as
        ``make_vec_env(task, 32, seed=seed)``, batched where the task allows); other envs keep their own copies
    :param fast_cpu: when the model is set up, switch this process to the CPU settings training runs fastest with:
        torch flushes denormal floats to zero (:func:`~sb3_marl.common.utils.flush_denormals`) and glibc keeps freed
        memory (:func:`~sb3_marl.common.utils.keep_freed_memory`); what each gains: docs/performance.md. Both change
        the whole process, not only this model; results change only below 1.2e-38. ``False`` leaves the process as
        it is
    :param compile_agent_models: run a round's agent-model steps (eq 2.27, every model at once, in closed form,
        each with its Adam step) as ``torch.compile`` graphs of several steps: faster for long runs, once their
        compilation (seconds, once per process) is paid; the same results as the eager steps to float rounding.
        Where it cannot compile (no C++ compiler, a device other than the CPU, actions that are not all simplices,
        Adam options the graphs do not write out), the steps run eagerly and a warning says why. The zoo turns it
        on for runs of at least 300,000 env steps
    :param stats_window_size: episodes in the rollout statistics
    :param tensorboard_log: TensorBoard log folder
    :param verbose: 0, 1 or 2
    :param seed: seed of all random generators
    :param device: torch device
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "Mlp": MlpPolicy}
    policy: MADDPGPolicy
    replay_buffer: MultiAgentReplayBuffer
    #: the thesis text's choices with the thesis code's items of ``thesis_code_compat`` (maddpg/semantics.py)
    semantics_class: ClassVar[type[ThesisSemantics]] = ThesisSemantics
    semantics: ThesisSemantics

    def __init__(
        self,
        policy: str | type[MADDPGPolicy],
        env: GymEnv | str | ParallelEnv | None,
        learning_rate: float = 1e-3,
        critic_learning_rate: float | Schedule = 1e-2,
        buffer_size: int = 1_000_000,
        learning_starts: int | None = None,
        batch_size: int = 1024,
        tau: float = 0.01,
        gamma: float = 0.95,
        train_freq: int = 100,
        gradient_steps: int = 1,
        gumbel_temperature: float = 1.0,
        actor_logit_reg: float = 1e-3,
        max_grad_norm: float = 0.5,
        critic_inputs: str = "joint",
        other_obs_sigma: float = 0.0,
        other_act_tau: float | None = None,
        use_agent_models: bool = False,
        model_learning_rate: float | Schedule = 1e-4,
        model_gradient_steps: int = 20,
        model_batch_size: int = 64,
        model_window: int = 5000,
        model_entropy_coef: float = 1e-3,
        thesis_code_compat: bool | str | list[str] = False,
        policy_kwargs: dict[str, Any] | None = None,
        n_envs: int | None = None,
        max_episode_steps: int | None = None,
        fast_cpu: bool = True,
        compile_agent_models: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if env is None and _init_setup_model:  # load() builds the model without an env and sets it up itself
            raise ValueError(
                f"{type(self).__name__} needs an env: a task name (e.g. 'spread'), a PettingZoo ParallelEnv, a "
                "MultiAgentEnv or a VecEnv of them"
            )
        validate_noise(other_obs_sigma, other_act_tau)
        if critic_inputs not in CRITIC_INPUTS:
            raise ValueError(f"critic_inputs must be one of {CRITIC_INPUTS}, got {critic_inputs!r}")
        if critic_inputs == "observations" and use_agent_models:
            raise ValueError(
                "critic_inputs='observations' observes no other agent's action, so there is nothing for the agent "
                "models to learn from (they fit the observed actions, eq 2.27): set use_agent_models=False (the critic "
                "targets then take the others' target actors on i's view of their observations)"
            )
        if critic_inputs == "observations" and other_act_tau is not None:
            raise ValueError(
                f"other_act_tau={other_act_tau!r} puts noise on the other agents' observed actions, which "
                "critic_inputs='observations' does not observe: leave it None"
            )
        if learning_starts is None:
            learning_starts = self.default_learning_starts(positive_int("batch_size", batch_size))
        positive_int("model_gradient_steps", model_gradient_steps, minimum=0)
        positive_int("model_batch_size", model_batch_size)
        positive_int("model_window", model_window)
        positive_float("gumbel_temperature", gumbel_temperature)
        positive_float("max_grad_norm", max_grad_norm)
        positive_float("actor_logit_reg", actor_logit_reg, allow_zero=True)
        positive_float("model_entropy_coef", model_entropy_coef, allow_zero=True)

        self.critic_learning_rate = critic_learning_rate
        self.gumbel_temperature = gumbel_temperature
        self.actor_logit_reg = actor_logit_reg
        self.max_grad_norm = max_grad_norm
        self.critic_inputs = critic_inputs
        self.other_obs_sigma = float(other_obs_sigma)
        self.other_act_tau = None if other_act_tau is None else float(other_act_tau)
        self.use_agent_models = use_agent_models
        self.model_learning_rate = model_learning_rate
        self.model_gradient_steps = model_gradient_steps
        self.model_batch_size = model_batch_size
        self.model_window = model_window
        self.model_entropy_coef = model_entropy_coef
        self.semantics = self.make_semantics(thesis_code_compat)
        self.thesis_code_compat = self.semantics.selection  # False, True or the names of the items
        self.fast_cpu = bool(fast_cpu)
        if not isinstance(compile_agent_models, bool):
            raise ValueError(f"compile_agent_models must be True or False, got {compile_agent_models!r}")
        self.compile_agent_models = compile_agent_models

        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            policy_kwargs=policy_kwargs,
            n_envs=n_envs,
            max_episode_steps=max_episode_steps,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
        )
        if _init_setup_model:
            self._setup_model()

    def _set_optimizer_learning_rates(self) -> None:
        """The critics' and agent models' optimizers at their rates for the progress now (constants or schedules);
        the actors' follows ``learning_rate`` through SB3's ``_update_learning_rate``."""
        progress = self._current_progress_remaining
        for name, optimizer, schedule in (
            ("critic_learning_rate", self.policy.critic_optimizer, self.critic_lr_schedule),
            ("model_learning_rate", self.policy.model_optimizer, self.model_lr_schedule),
        ):
            if optimizer is None:
                continue
            lr = schedule(progress)
            for group in optimizer.param_groups:
                group["lr"] = lr
            if callable(getattr(self, name)) and getattr(self, "_logger", None) is not None:
                self.logger.record(f"train/{name}", lr)

    @classmethod
    def make_semantics(cls, thesis_code_compat: bool | str | list[str]) -> ThesisSemantics:
        """The object that holds every choice where the thesis text and the thesis code differ (a wrong
        ``thesis_code_compat`` raises a ValueError that lists the accepted names)."""
        return cls.semantics_class.of(thesis_code_compat)

    def _task_kwargs(self, env: Any) -> dict[str, Any]:
        return self.semantics.task_kwargs(env)

    @classmethod
    def task_kwargs_of(cls, data: dict[str, Any], env: Any) -> dict[str, Any]:
        return cls.make_semantics(data.get("thesis_code_compat", False)).task_kwargs(env)

    # -- the update: Algorithm 2, all agents at once (their tensors carry the agents on the first axis) -------
    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` update rounds of all agents: the agent models (Algorithm 4), then on one batch each
        agent's critic (eq 2.25) and actor (eq 2.24), then Polyak averaging of every target network."""
        policy = self.policy
        policy.set_training_mode(True)
        # Only the actors follow learning_rate (which may be a schedule); critics and models keep their own.
        self._update_learning_rate([policy.actor_optimizer])
        self._set_optimizer_learning_rates()
        per_round: list[th.Tensor] = []  # each round's statistics, moved to the host once at the end (one sync)
        for _ in range(gradient_steps):
            if self.use_agent_models:
                self._train_agent_models()
            batch = self._sample_batch(batch_size)
            results: dict[str, th.Tensor] = {}
            for step in self.semantics.update_order():  # critic, actor (Algorithm 2/3); the thesis code: actor first
                results.update(self._critic_step(batch) if step == "critic" else self._actor_step(batch))
            polyak_update(policy.critics.parameters(), policy.critics_target.parameters(), self.tau)
            polyak_update(policy.actors.parameters(), policy.actors_target.parameters(), self.tau)
            per_round.append(th.stack([results[key].detach() for key in ("critic_loss", "actor_loss", "q_mean")]))
            self._n_updates += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if per_round:
            values = th.stack(per_round).cpu().numpy().astype(np.float64)  # (rounds, 3, agents)
            for i, name in enumerate(self.agent_spec.names):
                for k, key in enumerate(("critic_loss", "actor_loss", "q_mean")):
                    self.logger.record(f"train/{name}/{key}", float(np.mean(values[:, k, i])))

    def critic_targets(self, batch: MultiAgentSamples) -> th.Tensor:
        """Eq 2.26 / 2.28: ``y_i = r_i + gamma (1 - d) Q'_i(o', a')`` for every agent i, in agent i's view.

        :return: ``(n, B, 1)``
        """
        policy = self.policy
        with th.no_grad():
            next_actions = self._target_actions(batch)  # a' (eq 2.26 / 2.28)
            q_next = policy.critics_target(policy.critic_inputs_all(batch.next_obs, next_actions))  # Q'_i(o', a')
            rewards = batch.rewards.movedim(-1, 0).unsqueeze(-1)  # r_i: each agent's own reward
            return rewards + self.gamma * (1.0 - batch.terminated) * q_next

    def critic_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Eq 2.25: ``mean (y_i - Q_i(o, a))^2``, summed over agents (each critic's gradient comes only from its own
        term).

        :return: the total, and per agent the loss and the mean Q ``(n,)``
        """
        policy = self.policy
        targets = self.critic_targets(batch)
        q = policy.critics(policy.critic_inputs_all(batch.obs, batch.actions))  # Q_i(o, a), agent i's view of o, a
        losses = self._batch_mean((q - targets) ** 2, batch, "critic")
        return losses.sum(), losses, self._batch_mean(q.detach(), batch)

    def actor_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """Eq 2.24 as a loss: ``-Q_i(o, a_-i, mu_i(o_i)) + reg * mean(logits_i^2)``, ``a_-i`` from agent i's view.

        :return: the total and per agent the loss ``(n,)``
        """
        policy = self.policy
        logits = policy.actor_logits(batch.obs)  # mu_i(o_i), with gradient
        own_replaced = policy.with_own_actions(batch.actions, policy.joint_actions(logits))  # (a_-i, mu_i(o_i))
        q = policy.critics(policy.critic_inputs_all(batch.obs, own_replaced))
        regularizer = policy.logit_sq_mean(logits)
        losses = -self._batch_mean(q, batch, "actor_q") + self.actor_logit_reg * self._batch_mean(
            regularizer, batch, "actor_reg"
        )
        return losses.sum(), losses

    def _target_actions(self, batch: MultiAgentSamples) -> th.Tensor:
        """The joint next action ``a'`` in every agent i's view (eq 2.26 / 2.28; 3.3): ``a'_i = mu'_i(o'_i)``, and for
        every other agent j i's model of j (with agent models) or j's target actor, on agent i's view of ``o'_j``;
        softmax probabilities (deterministic), as in the thesis code.

        :return: ``(n, ..., joint_action)``
        """
        policy = self.policy
        if self.use_agent_models and policy.agent_models is not None:
            own = policy.target_actor_logits(batch.obs, batch.next_obs)  # mu'_i(o'_i)
            modelled = policy.model_next_logits(batch.obs, batch.next_obs)  # i's model of j on i's view of o'_j
            return policy.joint_actions(policy.view_logits(own, modelled))
        if self.observation_model.obs_noise:  # mu'_j on agent i's view of o'_j, for every (j, i)
            return policy.joint_actions(policy.target_actor_logits(batch.obs, batch.next_obs, every_view=True))
        # every view holds the exact observations: each target actor once, its action the same in all views
        own = policy.target_actor_logits(batch.obs, batch.next_obs)
        return policy.joint_actions(own).unsqueeze(0).expand(self.agent_spec.n_agents, *batch.next_obs.shape[1:-1], -1)

    def _critic_step(self, batch: MultiAgentSamples) -> dict[str, th.Tensor]:
        """One Adam step of every critic on :meth:`critic_loss`."""
        policy = self.policy
        total, losses, q_values = self.critic_loss(batch)
        policy.critic_optimizer.zero_grad()
        total.backward()
        self._clip(policy.critics)
        policy.critic_optimizer.step()
        return {"critic_loss": losses, "q_mean": q_values}

    def _actor_step(self, batch: MultiAgentSamples) -> dict[str, th.Tensor]:
        """One Adam step of every actor on :meth:`actor_loss`."""
        policy = self.policy
        # The actor loss differentiates through the critics but must not leave gradients in them; freezing
        # their parameters also skips computing those gradients (a third of the backward pass).
        policy.critics.requires_grad_(False)
        try:
            total, losses = self.actor_loss(batch)
            policy.actor_optimizer.zero_grad()
            total.backward()
        finally:
            policy.critics.requires_grad_(True)
        self._clip(policy.actors)
        policy.actor_optimizer.step()
        return {"actor_loss": losses}

    def _batch_mean(self, x: th.Tensor, batch: MultiAgentSamples, term: str | None = None) -> th.Tensor:
        """Per agent, the mean of ``x`` ``(n, ..., k)`` over the batch -> ``(n,)``: over the valid steps of episode
        batches, except where the semantics count the padding in the loss ``term`` (``"critic"``, ``"actor_q"``,
        ``"actor_reg"``; ``ThesisSemantics.loss_mean``)."""
        return self.semantics.loss_mean(x, batch.mask, term)

    def _clip(self, modules: th.nn.Module) -> None:
        """Clip each agent's gradient norm separately (each agent is its own learner)."""
        if isinstance(modules, StackedMLP):
            modules.clip_grad_norm_(self.max_grad_norm)
            return
        for module in modules:
            th.nn.utils.clip_grad_norm_(module.parameters(), self.max_grad_norm)

    def _log_time_statistics(self) -> dict[str, float]:
        stats = self._agent_model_stats() if self.use_agent_models else {}
        return {f"train/{key}": value for key, value in stats.items()}

    # -- storage, set-up, saving ---------------------------------------------------------------------------
    def _sample_batch(self, batch_size: int) -> MultiAgentSamples:
        """The batch of an update (eq 2.25: ``o, a, r, o' ~ U(R_i)``), as the semantics draw it."""
        return self.semantics.sample_transitions(self.replay_buffer, batch_size)

    def _buffer_episodes(self) -> int:
        """Rows (episodes) of the replay storage: ``buffer_size`` counts transitions, so enough rows for that
        many steps of full-length episodes."""
        return episodes_for_transitions(self.buffer_size, self.max_episode_steps)

    def _make_replay_buffer(self) -> MultiAgentReplayBuffer:
        return MultiAgentReplayBuffer(
            self._buffer_episodes(),
            self.max_episode_steps,
            self.agent_spec,
            self.observation_model,
            device=self.device,
            n_envs=self.n_envs,
            seed=self.seed,
            noise_draws=self.semantics.noise_draws,
            recent_window=self.model_window,
        )

    def _setup_model(self) -> None:
        if self.fast_cpu and self.device.type == "cpu":  # CPU settings: nothing to gain for a model on a GPU
            # process-wide, by choice: see the fast_cpu parameter (False leaves the process as it is)
            flush_denormals()
            keep_freed_memory()
        self._compile_fallback: str | None = None
        self._setup_lr_schedule()
        # the critics' and agent models' rates may be schedules too (functions of the progress remaining, as SB3's)
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)
        self.model_lr_schedule = FloatSchedule(self.model_learning_rate)
        self.set_random_seed(self.seed)
        self.semantics = self.make_semantics(self.thesis_code_compat)  # again: load() sets the flag after __init__
        self.observation_model = OtherAgentsObservationModel(
            self.agent_spec,
            self.other_obs_sigma,
            self.other_act_tau,
            simplices=self.semantics.action_simplices,
        )
        if self.replay_buffer is None:
            self.replay_buffer = self._make_replay_buffer()
        kwargs = dict(self.policy_kwargs)
        kwargs.update(
            agent_spec=self.agent_spec,
            critic_lr=self.critic_lr_schedule(1.0),
            model_lr=self.model_lr_schedule(1.0),
            critic_inputs=self.critic_inputs,
            use_agent_models=self.use_agent_models,
            gumbel_temperature=self.gumbel_temperature,
        )
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)
        self.policy = self.policy.to(self.device)
        self._choose_model_round()
        self.train_freq = TrainFreq(
            int(self.train_freq if isinstance(self.train_freq, int) else self.train_freq.frequency),
            TrainFrequencyUnit.STEP,
        )

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "observation_model",
            "semantics",
            "_last_model_step",
            "_compile_fallback",
            "_model_round",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        names = ["policy", "policy.actor_optimizer", "policy.critic_optimizer"]
        if self.policy.model_optimizer is not None:
            names.append("policy.model_optimizer")
        return names, []

    @classmethod
    def default_learning_starts(cls, batch_size: int) -> int:
        """openai/maddpg trains once the buffer holds ``batch_size x 25`` transitions."""
        return batch_size * cls.default_max_episode_steps

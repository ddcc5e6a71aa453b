"""SB3's ``OffPolicyAlgorithm`` for multi-agent envs: what MADDPG-style algorithms share and is not their method.

It resolves task names / ParallelEnvs into our VecEnv, counts every frequency in environment steps (the update
rounds of :meth:`learn`), collects with the policy's exploration and stores exactly the soft action vectors sent to
the env, checks ``predict``'s input, loads models onto task names, and logs per-agent returns. The algorithm
(:class:`sb3_marl.MADDPG`) brings its networks, replay storage and ``train``.
"""

from __future__ import annotations

import io
import math
import pathlib
import warnings
from collections import deque
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_marl.envs.adapter import MultiAgentEnv, env_actions, get_agent_spec, get_max_episode_steps
from sb3_marl.envs.agents import AgentSpec
from sb3_marl.envs.vec_env import make_vec_env

SelfMultiAgentOffPolicy = TypeVar("SelfMultiAgentOffPolicy", bound="MultiAgentOffPolicyAlgorithm")


def positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def positive_float(name: str, value: Any, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{name} must be a number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def resolve_max_episode_steps(given: int | None, from_env: int | None) -> int:
    """The replay storage's time axis: ``max_episode_steps`` where given, else the env's episode limit (mpe2's
    ``max_cycles``, a ``max_episode_steps`` attribute); an env that tells none needs it given (no guess)."""
    if given is not None:
        return positive_int("max_episode_steps", given)
    if from_env is None:
        raise ValueError(
            "the env does not tell its episode length (no max_cycles or max_episode_steps attribute): pass "
            "max_episode_steps=N, the longest episode it runs (the replay storage keeps whole episodes)"
        )
    return int(from_env)


def _algorithms() -> list[type]:
    out, todo = [], [MultiAgentOffPolicyAlgorithm]
    while todo:
        for sub in todo.pop().__subclasses__():
            out.append(sub)
            todo.append(sub)
    return out


class WrongAlgorithmError(ValueError):
    """A saved model of another algorithm (``owner``, its class) than the one loading it."""

    def __init__(self, message: str, owner: type) -> None:
        super().__init__(message)
        self.owner = owner


def check_saved_algorithm(cls: type, policy_class: Any, path: Any) -> None:
    """Refuse a saved model whose policy belongs to another algorithm (e.g. ``RecMADDPG.load`` of a MADDPG file).

    The file's algorithm is the one with the most specific policy class the saved policy derives from (Rec-MADDPG's
    derives from MADDPG's).
    """
    if not isinstance(policy_class, type):
        return
    bases = {base: algo for algo in reversed(_algorithms()) for base in algo.policy_aliases.values()}
    matching = [base for base in bases if issubclass(policy_class, base)]
    if not matching:
        return
    closest = max(matching, key=lambda base: len(base.__mro__))
    if closest not in cls.policy_aliases.values():
        owner = bases[closest]
        raise WrongAlgorithmError(
            f"{path} holds a {owner.__name__} model (policy {policy_class.__name__}), not a {cls.__name__} one: "
            f"load it with {owner.__name__}.load",
            owner,
        )


class EnvStepProgressBar(ProgressBarCallback):
    """SB3's progress bar, ending at the env steps asked for: the last vector step may pass them (n_envs at a time),
    the bar does not (SB3's shows 3,008/3,000 for learn(3000) on 32 copies)."""

    def _on_step(self) -> bool:
        self.pbar.update(min(self.training_env.num_envs, self.pbar.total - self.pbar.n))
        return True


def _env_attr(env: VecEnv, name: str) -> Any:
    """The first copy's attribute ``name`` of a VecEnv, None where it has none."""
    try:
        return env.get_attr(name, indices=[0])[0]
    except AttributeError:
        return None


class MultiAgentOffPolicyAlgorithm(OffPolicyAlgorithm):
    """Base of MADDPG and Rec-MADDPG: SB3's parameters, see :class:`sb3_marl.MADDPG`."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    #: the episode length of the warm-up rule (``learning_starts = batch_size x 25``: mpe2's default ``max_cycles``)
    default_max_episode_steps = 25
    #: env copies a task name gets: the zoo's ``n_envs`` for every task (its YAML files; a test keeps them equal)
    default_n_envs = 32

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | ParallelEnv | None,
        learning_rate: float | Schedule,
        buffer_size: int,
        learning_starts: int,
        batch_size: int,
        tau: float,
        gamma: float,
        train_freq: int | tuple[int, str],
        gradient_steps: int,
        policy_kwargs: dict[str, Any] | None = None,
        n_envs: int | None = None,
        max_episode_steps: int | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
    ) -> None:
        if isinstance(train_freq, tuple):
            if len(train_freq) != 2 or train_freq[1] != "step":
                raise ValueError(f"train_freq counts environment steps: give an int or (n, 'step'), got {train_freq!r}")
            train_freq = train_freq[0]
        train_freq = positive_int("train_freq", train_freq)
        batch_size = positive_int("batch_size", batch_size)
        positive_int("learning_starts", learning_starts, minimum=0)
        positive_int("buffer_size", buffer_size)
        positive_int("gradient_steps", gradient_steps, minimum=0)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau!r}")

        # Resolve the policy alias and the env before BaseAlgorithm sees them (it would reject "MlpPolicy" for a
        # Dict observation space and send a task name to gym.make).
        if isinstance(policy, str):
            if policy not in self.policy_aliases:
                raise ValueError(
                    f"unknown policy {policy!r} for {type(self).__name__}; accepted: {list(self.policy_aliases)}"
                )
            policy = self.policy_aliases[policy]
        if env is not None:
            env = self._wrap_env(env, verbose, n_envs=n_envs, seed=seed, task_kwargs=self._task_kwargs(env))
            self.agent_spec: AgentSpec = get_agent_spec(env)
            #: the time axis of the episodic replay storage: the longest episode, given or the env's own
            self.max_episode_steps = resolve_max_episode_steps(max_episode_steps, get_max_episode_steps(env))

        super().__init__(
            policy=policy,
            env=env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self._agent_ep_returns: deque = deque(maxlen=stats_window_size)

    # -- environments ----------------------------------------------------------------------------------
    @classmethod
    def _wrap_env(
        cls,
        env: Any,
        verbose: int = 0,
        monitor_wrapper: bool = True,
        n_envs: int | None = None,
        seed: int | None = None,
        task_kwargs: dict[str, Any] | None = None,
    ) -> VecEnv:
        """A task name, a ParallelEnv, a :class:`MultiAgentEnv` or a VecEnv of them -> our VecEnv.

        A task name gets the VecEnv the zoo builds: ``n_envs`` copies (default :attr:`default_n_envs`, the zoo's),
        the batched simulator where it implements the task (``make_vec_env(backend="auto")``), seeded with
        ``seed``, built with ``task_kwargs`` (what the model's semantics build its tasks with, e.g. the thesis
        code's version of a thesis task). A ParallelEnv instance cannot be copied: it is one env copy on the mpe2
        path (the batched simulator builds the thesis tasks from their names). An env given as an object is used
        as it is; one built otherwise than ``task_kwargs`` say warns.
        """
        task_kwargs = task_kwargs or {}
        if n_envs is not None and (isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1):
            raise ValueError(f"n_envs must be a positive integer or None (the default copies), got {n_envs!r}")
        if isinstance(env, str):
            return make_vec_env(env, n_envs=int(n_envs or cls.default_n_envs), seed=seed, **task_kwargs)
        vec_env = cls._wrap_env_object(env, n_envs, seed)
        built = {key: _env_attr(vec_env, key) for key in task_kwargs}
        differing = {key: value for key, value in task_kwargs.items() if built[key] not in (None, value)}
        if differing:
            warnings.warn(
                f"{cls.__name__}'s semantics build its tasks with {differing}, the env given was built with "
                f"{ {key: built[key] for key in differing} }: pass the task name (its version is then built), or "
                "build the env so (for the thesis code's tasks, thesis_code=True; docs/deviations.md, Tasks)",
                stacklevel=3,
            )
        return vec_env

    @classmethod
    def _wrap_env_object(cls, env: Any, n_envs: int | None, seed: int | None) -> VecEnv:
        if isinstance(env, AECEnv):  # PettingZoo's turn-based API: the same env, stepped in parallel
            env = aec_to_parallel(env)
        if isinstance(env, ParallelEnv):
            if n_envs not in (None, 1):
                raise ValueError(
                    f"n_envs={n_envs}: a ParallelEnv instance is one env copy; pass the task name, or "
                    "make_vec_env(a function returning a new ParallelEnv, n_envs), for more"
                )
            return make_vec_env(env, seed=seed)
        if n_envs is not None and getattr(env, "num_envs", 1) != n_envs:
            raise ValueError(
                f"n_envs={n_envs} applies to a task name; the env given has {getattr(env, 'num_envs', 1)} copies"
            )
        if isinstance(env, VecEnv):
            get_agent_spec(env)  # raises a clear error for a VecEnv of something else
            return env
        if isinstance(getattr(env, "unwrapped", None), MultiAgentEnv):
            wrapped = env if isinstance(env, Monitor) else Monitor(env)
            return DummyVecEnv([lambda: wrapped])
        raise ValueError(
            f"unsupported env {env!r}: give a task name, a PettingZoo ParallelEnv (or AECEnv), a MultiAgentEnv or a "
            "VecEnv of them"
        )

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's, with its progress bar capped at the env steps asked for (:class:`EnvStepProgressBar`)."""
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, EnvStepProgressBar()])
        callback.init_callback(self)
        return callback

    def _task_kwargs(self, env: Any) -> dict[str, Any]:
        """What a task given as ``env`` is built with (MADDPG: what its semantics say; none here)."""
        return {}

    @classmethod
    def task_kwargs_of(cls, data: dict[str, Any], env: Any) -> dict[str, Any]:
        """:meth:`_task_kwargs` of a model saved with the parameters ``data``."""
        return {}

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        # a task name: as many copies as the model collects with now
        n_envs = self.n_envs if isinstance(env, str) else None
        env = self._wrap_env(env, self.verbose, n_envs=n_envs, task_kwargs=self._task_kwargs(env))
        spec = get_agent_spec(env)
        if spec != self.agent_spec:
            raise ValueError(
                f"the new env's agents {spec.to_dict()} differ from the model's {self.agent_spec.to_dict()}"
            )
        super().set_env(env, force_reset=force_reset)

    # -- model -----------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | pathlib.Path | io.BufferedIOBase, env: Any = None, **kwargs: Any):  # type: ignore[override]
        """SB3's ``load``; a task name as ``env`` gets as many copies as the model was saved with. A file of another
        algorithm is refused, naming it; hyperparameters given as ``kwargs`` replace the saved ones (SB3's rule),
        the critics' and agent models' learning rates included.
        """
        data, _, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
        if hasattr(path, "seek"):
            path.seek(0)
        data = data or {}
        check_saved_algorithm(cls, data.get("policy_class"), path)
        if isinstance(env, str):
            n_envs = int(data.get("n_envs") or cls.default_n_envs)
            env = cls._wrap_env(env, n_envs=n_envs, task_kwargs=cls.task_kwargs_of(data, env))
        model = super().load(path, env=env, **kwargs)
        model._set_optimizer_learning_rates()  # a loaded optimizer state brings the saved rate
        return model

    def _set_optimizer_learning_rates(self) -> None:
        """Optimizers whose rate is a hyperparameter of their own (MADDPG: the critics', the agent models') at its
        value for the progress now; the actors' follows ``learning_rate`` at every update (SB3's)."""

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        buffer = load_from_pkl(path, self.verbose)
        expected = type(self.replay_buffer)
        if not isinstance(buffer, expected):
            raise ValueError(f"{path} holds a {type(buffer).__name__}, expected a {expected.__name__}")
        if buffer.spec != self.agent_spec:
            raise ValueError(f"the replay buffer in {path} was stored for other agents: {buffer.spec.to_dict()}")
        buffer.device = self.device
        self.replay_buffer = buffer

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict`` for a dict of the agents' observations (one or a batch); the joint action (softmax
        probabilities per action sub-space when ``deterministic``). A wrong structure is a ValueError naming the
        expected one."""
        spec = self.agent_spec
        expected = ", ".join(f"{name!r}: (..., {dim})" for name, dim in zip(spec.names, spec.obs_dims))
        if not isinstance(observation, dict):
            raise ValueError(
                f"predict expects a dict of the agents' observations {{{expected}}}, got a {type(observation).__name__}"
                + (f" of shape {np.shape(observation)}" if hasattr(observation, "shape") else "")
            )
        missing = [name for name in spec.names if name not in observation]
        extra = [key for key in observation if key not in spec.names]
        bad = [
            f"{name!r} has shape {np.shape(observation[name])}"
            for name, dim in zip(spec.names, spec.obs_dims)
            if name in observation and (np.ndim(observation[name]) == 0 or np.shape(observation[name])[-1] != dim)
        ]
        if missing or extra or bad:
            problems = [f"missing {missing}"] * bool(missing) + [f"unknown keys {extra}"] * bool(extra) + bad
            raise ValueError(f"predict expects the agents' observations {{{expected}}}: {'; '.join(problems)}")
        return super().predict(observation, state, episode_start, deterministic)

    def predict_env_actions(
        self,
        observations: dict[str, np.ndarray],
        env: ParallelEnv,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[dict[str, Any], tuple[np.ndarray, ...] | None]:
        """:meth:`predict` for a PettingZoo ``ParallelEnv``: its ``{agent: observation}`` dict in, the
        ``{agent: action}`` dict its ``step`` takes out (a Discrete agent's index, a MultiDiscrete agent's indices,
        a Box agent's values, an MPE agent's soft vector), with the recurrent state where the policy has one::

            obs, _ = parallel_env.reset()
            actions, state = model.predict_env_actions(obs, parallel_env, deterministic=True)
            obs, rewards, terminations, truncations, infos = parallel_env.step(actions)

        :param observations: one observation per agent of ``env`` (the agents of the model)
        :param env: the ParallelEnv (its action spaces say which form each agent's action takes)
        :param state: the recurrent actors' state returned by the previous call (None for the first)
        :param episode_start: ``[True]`` at the first step of an episode (recurrent actors)
        :param deterministic: the policy's most likely actions instead of samples of its exploration distribution
        """
        joint, state = self.predict(
            {name: np.asarray(observations[name], dtype=np.float32)[None] for name in self.agent_spec.names}
            if all(name in observations for name in self.agent_spec.names)
            else observations,
            state,
            episode_start,
            deterministic,
        )
        spaces_by_agent = {name: env.action_space(name) for name in self.agent_spec.names}
        return env_actions(self.agent_spec, spaces_by_agent, joint[0]), state

    # -- collecting ----------------------------------------------------------------------------------
    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        """Exploration: each agent's Gumbel-Softmax sample, also during warm-up (the untrained policy's own
        distribution, as in openai/maddpg; not ``action_space.sample()``). The soft vector sent to the env is
        stored unchanged (no rescaling to [-1, 1])."""
        self.policy.set_training_mode(False)
        action = self.policy.explore(self._last_obs).reshape(n_envs, -1).astype(np.float32)
        return action, action

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        for idx, info in enumerate(infos):
            if info.get("agent_returns") is not None and (dones is None or dones[idx]):
                self._agent_ep_returns.append(np.asarray(info["agent_returns"], dtype=np.float64))

    def collect_rollouts(self, *args: Any, **kwargs: Any):
        # SB3 dumps the logs inside its loop over the envs that finished, at every log_interval-th episode: with
        # many copies finishing together it would show the count at the first of them (4 of 32). The dump is
        # deferred to the end of the chunk, with every episode counted.
        self._collecting, self._dump_pending = True, False
        try:
            return super().collect_rollouts(*args, **kwargs)
        finally:
            self._collecting = False
            if self._dump_pending:
                self.dump_logs()

    def dump_logs(self) -> None:
        if getattr(self, "_collecting", False):
            self._dump_pending = True
            return
        # once per env step count is enough (a chunk that dumped needs no second dump at the same step)
        if getattr(self, "_last_dump_step", None) == self.num_timesteps:
            return
        self._last_dump_step = self.num_timesteps
        for key, value in self._log_time_statistics().items():
            self.logger.record(key, value)
        if self._agent_ep_returns:
            returns = np.stack(list(self._agent_ep_returns))
            for i, name in enumerate(self.agent_spec.names):
                self.logger.record(f"rollout/{name}/ep_rew_mean", float(returns[:, i].mean()))
            teams = self.agent_spec.teams
            if len(teams) > 1:  # mixed and competitive tasks: each team's mean return (general-sum: not the agents')
                for team, members in teams.items():
                    self.logger.record(f"rollout/team_{team}/ep_rew_mean", float(returns[:, list(members)].mean()))
        super().dump_logs()

    def _log_time_statistics(self) -> dict[str, float]:
        """Statistics that only feed the logs, computed once per dump instead of every update round (none here)."""
        return {}

    def _updates_due(self, steps_before: int, steps_after: int) -> int:
        """Update rounds whose train_freq boundary was crossed (in env steps) at or after learning_starts."""
        freq = self.train_freq.frequency
        first_k = max(steps_before // freq + 1, math.ceil(max(self.learning_starts, 1) / freq))
        last_k = steps_after // freq
        return max(0, last_k - first_k + 1)

    def learn(
        self: SelfMultiAgentOffPolicy,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMultiAgentOffPolicy:
        """Train for ``total_timesteps`` environment steps (one joint step of all agents = 1, whatever n_envs).

        One update round of all agents (``gradient_steps`` updates each) per ``train_freq`` env steps; the
        remainder carries over vector steps, so the update-to-data ratio does not depend on ``n_envs``.
        """
        # TensorBoard runs are named after the algorithm (MADDPG_1, RecMADDPG_1), as SB3's are.
        tb_log_name = tb_log_name or type(self).__name__
        # a fresh learn() that ends before the first update (the zoo's chunks continue a run: it checks the whole)
        if reset_num_timesteps and total_timesteps <= self.learning_starts:
            warnings.warn(
                f"{type(self).__name__}.learn({total_timesteps:,}) ends at {total_timesteps:,} env steps, at or before "
                f"learning_starts = {self.learning_starts:,} (the first update): no update will be made; set "
                "learning_starts lower or learn longer",
                stacklevel=2,
            )
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None
        n_envs = self.env.num_envs
        freq = self.train_freq.frequency
        while self.num_timesteps < total_timesteps:
            steps_before = self.num_timesteps
            next_boundary = (steps_before // freq + 1) * freq
            # Stop at the next update boundary, or at the end of the run if that comes first.
            vec_steps = max(1, math.ceil((min(next_boundary, total_timesteps) - steps_before) / n_envs))
            rollout = self.collect_rollouts(
                self.env,
                train_freq=TrainFreq(vec_steps, TrainFrequencyUnit.STEP),
                action_noise=None,
                callback=callback,
                learning_starts=self.learning_starts,
                replay_buffer=self.replay_buffer,  # type: ignore[arg-type]
                log_interval=log_interval,
            )
            if not rollout.continue_training:
                break
            rounds = self._updates_due(steps_before, self.num_timesteps)
            if rounds > 0 and self.gradient_steps > 0 and self.replay_buffer.size() > 0:
                self.train(gradient_steps=self.gradient_steps * rounds, batch_size=self.batch_size)
        callback.on_training_end()
        return self

    # -- training ----------------------------------------------------------------------------------------

"""Peer benchmark: our MADDPG against AgileRL's MADDPG, side by side on one task with one set of settings.

    python benchmarks/peers.py ours --steps 300000 --seed 0
    python benchmarks/peers.py agilerl --steps 300000 --seed 0 [--venv DIR] [--install]
    python benchmarks/peers.py both --steps 300000 --seed 0 [--install]

``ours`` trains :class:`sb3_marl.MADDPG` in this Python. ``agilerl`` trains AgileRL's MADDPG: with ``--install`` it
first creates the venv ``--venv`` (default ``benchmarks/.peers_venv``) with ``python -m venv --system-site-packages``
and this Python's own site-packages after the venv's (a venv's packages, sb3_marl and SB3 among them, which
``--system-site-packages`` of a venv would not reach; :func:`make_venv`), and installs ``agilerl==2.58.0`` into it
with this Python's torch as a pip constraint (``torch==2.13.0`` here), so that pip never replaces torch (a CUDA
build); then it runs itself again in that venv. Without ``--install`` it runs
where AgileRL can be imported: the venv named by ``--venv``, else this Python, else the default venv if it exists.
``both`` runs the two, each in a new process, one after the other, merges their rows into
``benchmarks/results/peers.json`` (a row replaces the one of the same library, seed and env steps) and prints a
markdown table: env steps/s of training and the final greedy return.

The task and the settings (the same for both):

- mpe2 ``simple_speaker_listener_v4`` (``max_cycles=25``) with ``continuous_actions=True``: each agent sends a vector
  in the Box ``[0, 1]^n`` (3 for the speaker, 5 for the listener). Our MADDPG is built for these soft action vectors
  (Gumbel-Softmax actors); AgileRL's tutorial on this task uses ``continuous_actions=True`` too, and its MADDPG
  treats a Box as a continuous action (a tanh actor rescaled to the Box, Ornstein-Uhlenbeck exploration noise).
- the classic MADDPG settings: batch 1024, Adam learning rates 1e-3 (actors) and 1e-2 (critics), tau 0.01, gamma
  0.95, replay of 1e6 transitions, one update round of all agents per 100 env steps, the first round once
  ``batch_size * 25`` env steps are stored (openai/maddpg's rule; both sides count the same rounds, see
  :func:`updates_due`), ReLU hidden layers of 64 units.
- one torch thread on each side (``th.set_num_threads(1)``); the devices are the CPU.
- env copies: ours 32 (the default of a task name, the batched simulator), AgileRL 8 (its tutorials'
  ``num_envs = 8``, processes of ``AsyncPettingZooVecEnv`` through ``make_multi_agent_vect_envs``). Both are recorded.

What differs, because each library keeps its own algorithm:

- networks: ours are plain MLPs, actor ``obs -> 64 -> 64 -> action`` and critic ``(all obs, all actions) -> 64 -> 64
  -> 1``. AgileRL's actor is an encoder MLP and a head MLP, each with at least one hidden layer (``EvolvableMLP``
  asserts it), so it cannot be 64-64: :data:`AGILERL_NET_CONFIG` (64 units, ReLU, no LayerNorm, which AgileRL turns
  on by default) gives the actor ``obs -> 64 -> 64 (latent) -> 64 -> tanh`` and the critic ``all obs -> 64``, then
  the joint action joins it: ``-> 64 -> 1``.
- exploration: ours Gumbel-Softmax samples; AgileRL Ornstein-Uhlenbeck noise (scale 0.1) on the tanh outputs.
- updates: ours clip each network's gradient norm at 0.5 and add ``1e-3 * mean(logits^2)`` to the actor loss
  (openai/maddpg's choices, our defaults); AgileRL's do neither.
- AgileRL's loop stores what AgileRL's own training loop (``train_multi_agent_off_policy``) stores: the raw actor
  outputs, ``done`` = termination, and as the next observation of an episode's last step the first observation of
  the next episode (``AsyncPettingZooVecEnv`` resets within that step); MPE episodes end by truncation only, so
  every target bootstraps.
- AgileRL's tutorial loop learns every ``learn_step // num_envs`` vector steps (96 env steps for 100 and 8 copies);
  this loop counts env steps as ours does, so both make the same number of update rounds.

The greedy return (:func:`greedy_returns`): one evaluation loop for both over PettingZoo's parallel env, the mean over
``--eval-episodes`` (default 50) deterministic episodes of the mean-agent return (the sum over the steps of the mean
of the agents' rewards); episode ``e`` of seed ``s`` starts from ``reset(seed=10_000 + 1_000 * s + e)`` on both sides.
Ours acts with ``model.predict(..., deterministic=True)``, AgileRL's with ``get_action`` in eval mode (no noise), as
its ``test`` does. env steps/s counts the training loop alone (collection and updates), not the set-up or the
evaluation.

AgileRL 2.58.0 imports ``peft`` on ``import agilerl.algorithms`` but lists it only among its extras, so the install
adds ``peft==0.21.0`` (the version its ``llm`` extra pins); it also pins ``pettingzoo<1.27``, so the venv has
pettingzoo 1.26.1 over this Python's (both run mpe2 1.1's ``simple_speaker_listener_v4``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import site
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Any

import numpy as np
import torch as th
from machine_info import code_commit, machine
from stable_baselines3.common.callbacks import BaseCallback

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
RESULT_FILE = os.path.join(RESULTS, "peers.json")
DEFAULT_VENV = os.path.join(HERE, ".peers_venv")

TASK = "simple_speaker_listener_v4"
MAX_CYCLES = 25
#: the settings both sides train with
BATCH_SIZE = 1024
LR_ACTOR = 1e-3
LR_CRITIC = 1e-2
TAU = 0.01
GAMMA = 0.95
TRAIN_FREQ = 100
BUFFER_SIZE = 1_000_000
LEARNING_STARTS = BATCH_SIZE * 25
TORCH_THREADS = 1
#: env copies: ours, the default of a task name; AgileRL's, its tutorials' ``num_envs``
OURS_N_ENVS = 32
AGILERL_N_ENVS = 8
#: the first evaluation episode's seed is ``EVAL_SEED + EVAL_SEED_STRIDE * seed``
EVAL_SEED = 10_000
EVAL_SEED_STRIDE = 1_000
EVAL_EPISODES = 50

AGILERL_VERSION = "2.58.0"
#: installed beside AgileRL: 2.58.0 imports peft (agilerl/distributed/expert_parallel.py) but lists it in extras only
AGILERL_EXTRA_REQUIREMENTS = ("peft==0.21.0",)
#: AgileRL's nearest to 64-64 ReLU MLPs (see the module docstring): 64 units everywhere, ReLU, no LayerNorm
AGILERL_NET_CONFIG: dict[str, Any] = {
    "latent_dim": 64,
    "encoder_config": {"hidden_size": [64], "activation": "ReLU", "layer_norm": False},
    "head_config": {"hidden_size": [64], "activation": "ReLU", "layer_norm": False},
}
#: set in the environment of the process this script starts in the venv (no second re-execution)
REEXEC_MARK = "SB3_MARL_PEERS_IN_VENV"

#: a policy for the evaluation loop: the agents' observations in, the env's ``{agent: action}`` out
ActFn = Callable[[dict[str, np.ndarray]], dict[str, Any]]


# -- the shared parts: evaluation, update schedule, results -----------------------------------------------
def greedy_returns(
    act: ActFn,
    n_episodes: int = EVAL_EPISODES,
    seed: int = 0,
    continuous_actions: bool = True,
    max_cycles: int = MAX_CYCLES,
) -> list[float]:
    """The mean-agent return of each of ``n_episodes`` episodes of mpe2's ``simple_speaker_listener_v4`` under
    ``act``: the sum over the steps of the mean of the agents' rewards.

    :param act: the per-agent action function (deterministic for a greedy return)
    :param n_episodes: episodes; episode ``e`` starts from ``reset(seed=EVAL_SEED + EVAL_SEED_STRIDE * seed + e)``
    :param seed: the run's seed
    :param continuous_actions: mpe2's action mode
    :param max_cycles: episode length
    :return: one return per episode
    """
    from mpe2 import simple_speaker_listener_v4

    env = simple_speaker_listener_v4.parallel_env(continuous_actions=continuous_actions, max_cycles=max_cycles)
    returns = []
    try:
        for episode in range(n_episodes):
            observations, _ = env.reset(seed=EVAL_SEED + EVAL_SEED_STRIDE * seed + episode)
            total = 0.0
            while env.agents:
                observations, rewards, _, _, _ = env.step(act(observations))
                total += float(np.mean([rewards[name] for name in env.possible_agents]))
            returns.append(total)
    finally:
        env.close()
    return returns


def updates_due(steps_before: int, steps_after: int, train_freq: int, learning_starts: int) -> int:
    """Update rounds due when the env-step count goes from ``steps_before`` to ``steps_after``: one per multiple of
    ``train_freq`` crossed that is at least ``learning_starts`` (the rule of ``MADDPG.learn``, so both libraries
    update at env steps 25,600, 25,700, ...)."""
    first_k = max(steps_before // train_freq + 1, math.ceil(max(learning_starts, 1) / train_freq))
    return max(0, steps_after // train_freq - first_k + 1)


def make_row(
    library: str,
    version: str,
    seed: int,
    env_steps: int,
    n_envs: int,
    wall_s: float,
    update_rounds: int,
    returns: Sequence[float],
    learning_starts: int = LEARNING_STARTS,
    update_s: float | None = None,
) -> dict[str, Any]:
    """One result: the run's settings, its training speed and its final greedy return, with this process's machine
    and code commit.

    :param update_s: seconds of ``wall_s`` spent in the update rounds (drawing their batches included)
    """
    return {
        "library": library,
        "version": version,
        "seed": seed,
        "env_steps": int(env_steps),
        "n_envs": int(n_envs),
        "wall_s": round(float(wall_s), 3),
        "env_steps_per_s": round(env_steps / wall_s, 1) if wall_s > 0 else None,
        "learning_starts": int(learning_starts),
        "update_rounds": int(update_rounds),
        "update_s": None if update_s is None else round(float(update_s), 3),
        "final_greedy_return": round(float(np.mean(returns)), 4),
        "greedy_return_std": round(float(np.std(returns)), 4),
        "eval_episodes": len(returns),
        "torch_threads": th.get_num_threads(),
        "pettingzoo": metadata.version("pettingzoo"),
        "mpe2": metadata.version("mpe2"),
        "machine": machine(),
        "commit": code_commit(),
    }


def row_key(row: dict[str, Any]) -> tuple:
    return (row["library"], row["seed"], row["env_steps"])


def merge_rows(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``old`` with ``new`` added; a new row replaces an old one of the same library, seed and env steps."""
    keys = {row_key(row) for row in new}
    return [row for row in old if row_key(row) not in keys] + list(new)


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a markdown table."""
    lines = [
        "| library | version | seed | env steps | n_envs | wall s | of it updates s | env steps/s "
        "| greedy return (episodes) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        rate, update_s = row["env_steps_per_s"], row.get("update_s")
        lines.append(
            f"| {row['library']} | {row['version']} | {row['seed']} | {row['env_steps']:,} | {row['n_envs']} "
            f"| {row['wall_s']:.1f} | {'-' if update_s is None else f'{update_s:.1f}'} "
            f"| {'-' if rate is None else f'{rate:,.0f}'} | {row['final_greedy_return']:.2f} ({row['eval_episodes']}) |"
        )
    return "\n".join(lines)


def settings() -> dict[str, Any]:
    """The settings both sides train and evaluate with."""
    return {
        "task": TASK,
        "max_cycles": MAX_CYCLES,
        "continuous_actions": True,
        "batch_size": BATCH_SIZE,
        "lr_actor": LR_ACTOR,
        "lr_critic": LR_CRITIC,
        "tau": TAU,
        "gamma": GAMMA,
        "train_freq": TRAIN_FREQ,
        "buffer_size": BUFFER_SIZE,
        "default_learning_starts": LEARNING_STARTS,
        "torch_threads": TORCH_THREADS,
        "agilerl_net_config": AGILERL_NET_CONFIG,
        "eval_seed": f"{EVAL_SEED} + {EVAL_SEED_STRIDE} * seed + episode",
    }


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (the global generator the libraries draw from)
    th.manual_seed(seed)


# -- ours ---------------------------------------------------------------------------------------------------
def ours_act(model: Any) -> ActFn:
    """Our model's greedy action function: ``model.predict`` on the dict of the agents' observations, the joint
    action turned into the env's actions by the adapter (the soft vectors sent unchanged)."""
    from sb3_marl.envs import MultiAgentEnv, make_parallel_env

    adapter = MultiAgentEnv(make_parallel_env(TASK, max_cycles=MAX_CYCLES))
    names = model.agent_spec.names

    def act(observations: dict[str, np.ndarray]) -> dict[str, Any]:
        obs = {name: np.asarray(observations[name], dtype=np.float32) for name in names}
        joint, _ = model.predict(obs, deterministic=True)
        return adapter.to_env_actions(joint)

    return act


def make_ours(seed: int, n_envs: int = OURS_N_ENVS, learning_starts: int = LEARNING_STARTS) -> Any:
    """Our MADDPG with the settings of the benchmark (no agent models)."""
    from sb3_marl import MADDPG

    return MADDPG(
        "MlpPolicy",
        TASK,
        n_envs=n_envs,
        seed=seed,
        learning_rate=LR_ACTOR,
        critic_learning_rate=LR_CRITIC,
        buffer_size=BUFFER_SIZE,
        learning_starts=learning_starts,
        batch_size=BATCH_SIZE,
        tau=TAU,
        gamma=GAMMA,
        train_freq=TRAIN_FREQ,
        use_agent_models=False,
        device="cpu",
    )


class UpdateTimer(BaseCallback):
    """Seconds ``learn`` spends between two collections: the update rounds, their batches included."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0
        self._since: float | None = None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:  # the rounds follow
        self._since = time.perf_counter()

    def _on_rollout_start(self) -> None:
        self._add()

    def _on_training_end(self) -> None:  # after the last rounds
        self._add()

    def _add(self) -> None:
        if self._since is not None:
            self.seconds += time.perf_counter() - self._since
            self._since = None


def run_ours(
    steps: int,
    seed: int,
    n_envs: int = OURS_N_ENVS,
    eval_episodes: int = EVAL_EPISODES,
    learning_starts: int = LEARNING_STARTS,
) -> dict[str, Any]:
    """Train our MADDPG for ``steps`` env steps, then evaluate it greedily.

    :return: the result row
    """
    th.set_num_threads(TORCH_THREADS)
    seed_everything(seed)
    model = make_ours(seed, n_envs, learning_starts)
    timer = UpdateTimer()
    start = time.perf_counter()
    model.learn(steps, callback=timer)
    wall_s = time.perf_counter() - start
    env_steps = int(model.num_timesteps)
    rounds = int(model._n_updates)  # one per round (gradient_steps=1)
    returns = greedy_returns(ours_act(model), eval_episodes, seed)
    model.env.close()
    return make_row(
        "sb3_marl",
        metadata.version("sb3_marl"),
        seed,
        env_steps,
        n_envs,
        wall_s,
        rounds,
        returns,
        learning_starts,
        timer.seconds,
    )


# -- AgileRL ------------------------------------------------------------------------------------------------
def agilerl_act(agent: Any) -> ActFn:
    """AgileRL's greedy action function: ``get_action`` in eval mode (no exploration noise, as ``agent.test``), on a
    batch of one observation per agent; its first output is the action rescaled to the env's Box."""

    def act(observations: dict[str, np.ndarray]) -> dict[str, Any]:
        actions, _ = agent.get_action({name: np.asarray(obs)[None] for name, obs in observations.items()})
        return {name: np.asarray(action)[0] for name, action in actions.items()}

    return act


def run_agilerl(
    steps: int,
    seed: int,
    n_envs: int = AGILERL_N_ENVS,
    eval_episodes: int = EVAL_EPISODES,
    learning_starts: int = LEARNING_STARTS,
) -> dict[str, Any]:
    """Train AgileRL's MADDPG for ``steps`` env steps with the loop of its own off-policy multi-agent training
    (``agilerl.training.train_multi_agent_off_policy``, one agent and no evolution), then evaluate it greedily.

    :return: the result row
    """
    from agilerl.algorithms import MADDPG as AgileMADDPG
    from agilerl.components.data import MultiAgentTransition, transition_to_tensordict
    from agilerl.components.replay_buffer import ReplayBuffer
    from agilerl.components.sampler import Sampler
    from agilerl.utils.utils import make_multi_agent_vect_envs
    from mpe2 import simple_speaker_listener_v4

    th.set_num_threads(TORCH_THREADS)
    seed_everything(seed)
    env = make_multi_agent_vect_envs(
        env=simple_speaker_listener_v4.parallel_env,
        num_envs=n_envs,
        continuous_actions=True,
        max_cycles=MAX_CYCLES,
    )
    agent_ids = list(env.agents)
    agent = AgileMADDPG(
        observation_spaces=[env.single_observation_space(name) for name in agent_ids],
        action_spaces=[env.single_action_space(name) for name in agent_ids],
        agent_ids=agent_ids,
        net_config=AGILERL_NET_CONFIG,
        batch_size=BATCH_SIZE,
        lr_actor=LR_ACTOR,
        lr_critic=LR_CRITIC,
        learn_step=TRAIN_FREQ,
        gamma=GAMMA,
        tau=TAU,
        vect_noise_dim=n_envs,
        device="cpu",
    )
    memory = ReplayBuffer(max_size=BUFFER_SIZE, device="cpu")
    sampler = Sampler(memory=memory)

    agent.set_training_mode(True)
    obs, info = env.reset(seed=seed)
    env_steps = rounds = 0
    update_s = 0.0
    start = time.perf_counter()
    while env_steps < steps:
        action, raw_action = agent.get_action(obs=obs, infos=info)
        next_obs, reward, termination, truncation, info = env.step(action)
        transition = transition_to_tensordict(
            MultiAgentTransition(obs=obs, action=raw_action, reward=reward, next_obs=next_obs, done=termination)
        )
        transition.batch_size = th.Size([n_envs])
        memory.add(transition)
        due = updates_due(env_steps, env_steps + n_envs, TRAIN_FREQ, learning_starts)
        env_steps += n_envs
        started = time.perf_counter()
        for _ in range(due if len(memory) >= agent.batch_size else 0):
            agent.learn(sampler.sample(agent.batch_size))
            rounds += 1
        update_s += time.perf_counter() - started
        obs = next_obs
        done = np.all([np.logical_or(termination[name], truncation[name]) for name in agent_ids], axis=0).reshape(-1)
        agent.reset_action_noise([int(i) for i in np.flatnonzero(done)])
    wall_s = time.perf_counter() - start
    env.close()

    agent.set_training_mode(False)
    returns = greedy_returns(agilerl_act(agent), eval_episodes, seed)
    return make_row(
        "agilerl",
        metadata.version("agilerl"),
        seed,
        env_steps,
        n_envs,
        wall_s,
        rounds,
        returns,
        learning_starts,
        update_s,
    )


# -- AgileRL's venv -----------------------------------------------------------------------------------------
def venv_python(venv: str) -> str:
    return os.path.join(venv, "bin", "python")


def agilerl_importable(python: str = sys.executable) -> bool:
    """Whether ``python`` can import AgileRL's MADDPG."""
    if python == sys.executable:
        try:
            import agilerl.algorithms  # noqa: F401
        except ImportError:
            return False
        return True
    check = [python, "-c", "import agilerl.algorithms"]
    return subprocess.run(check, capture_output=True, check=False).returncode == 0


#: the .pth file that gives AgileRL's venv this Python's packages
OUTER_PTH = "peers-outer-site.pth"


def this_pythons_site_dirs() -> list[str]:
    """The site-packages folders of this Python: a venv's own ones come first (``venv --system-site-packages`` of
    a venv reaches the base interpreter's, not them: sb3_marl and SB3 installed into a venv would be missing)."""
    dirs = [*site.getsitepackages(), site.getusersitepackages()]
    return [d for d in dict.fromkeys(dirs) if os.path.isdir(d)]


def make_venv(venv: str) -> str:
    """``venv`` with the base interpreter's site packages and, after its own packages, this Python's (a ``.pth``
    file of ``site.addsitedir`` lines: their own ``.pth`` files, editable installs included, are read too), so that
    the AgileRL side imports what this side does (stable_baselines3, sb3_marl) with AgileRL's pins before them.

    :return: the venv's Python
    """
    python = venv_python(venv)
    if not os.path.exists(python):
        print(f"creating {venv}", flush=True)
        subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", venv], check=True)
    own = subprocess.run(
        [python, "-c", "import site; print(site.getsitepackages()[0])"], capture_output=True, text=True, check=True
    ).stdout.strip()
    lines = [f"import site; site.addsitedir({d!r})" for d in this_pythons_site_dirs() if d != own]
    with open(os.path.join(own, OUTER_PTH), "w") as f:
        f.write("\n".join(lines) + "\n")
    return python


def install_agilerl(venv: str) -> str:
    """Create ``venv`` (with this Python's site packages) and install AgileRL into it, this Python's torch pinned.

    :return: the venv's Python
    """
    python = make_venv(venv)
    have = subprocess.run(
        [python, "-c", "from importlib.metadata import version; print(version('agilerl'))"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    if have == AGILERL_VERSION and agilerl_importable(python):
        return python
    constraints = os.path.join(venv, "peers-constraints.txt")
    with open(constraints, "w") as f:
        f.write(f"torch=={th.__version__.split('+')[0]}\n")  # never a CUDA build in place of this one
    command = [python, "-m", "pip", "install", f"agilerl=={AGILERL_VERSION}", *AGILERL_EXTRA_REQUIREMENTS]
    print(f"installing: {' '.join(command)} -c {constraints}", flush=True)
    subprocess.run([*command, "-c", constraints], check=True)
    return python


def in_venv(venv: str) -> bool:
    return os.path.realpath(sys.prefix) == os.path.realpath(venv)


def agilerl_python(venv: str | None, install: bool) -> str | None:
    """The Python that runs the AgileRL side: ``sys.executable`` to run it here, another to run this script again
    there, or None (no AgileRL: a message says what to do)."""
    if install:
        target = venv or DEFAULT_VENV
        return sys.executable if in_venv(target) else install_agilerl(target)
    if venv is not None:
        if in_venv(venv) or os.environ.get(REEXEC_MARK):
            return sys.executable
        if not os.path.exists(venv_python(venv)):
            print(f"no venv at {venv}: add --install to create it", file=sys.stderr)
            return None
        return venv_python(venv)
    if agilerl_importable():
        return sys.executable
    if os.path.exists(venv_python(DEFAULT_VENV)) and not os.environ.get(REEXEC_MARK):
        return venv_python(DEFAULT_VENV)
    print(f"agilerl is not importable here: add --install (creates {DEFAULT_VENV}) or --venv DIR", file=sys.stderr)
    return None


# -- command line -------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, about in (
        ("ours", "our MADDPG, in this Python"),
        ("agilerl", "AgileRL's MADDPG, in its venv"),
        ("both", "the two one after the other, into benchmarks/results/peers.json"),
    ):
        p = sub.add_parser(name, help=about)
        p.add_argument("--steps", type=int, default=300_000, help="env steps of training")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
        p.add_argument(
            "--learning-starts",
            type=int,
            default=LEARNING_STARTS,
            help="env steps before the first update (default batch_size * 25; lower only for smoke tests)",
        )
        if name in ("ours", "both"):
            p.add_argument("--n-envs", type=int, default=OURS_N_ENVS, help="our env copies")
        if name in ("agilerl", "both"):
            p.add_argument("--agilerl-n-envs", type=int, default=AGILERL_N_ENVS, help="AgileRL's env copies")
            p.add_argument("--venv", default=None, help=f"AgileRL's venv (default {DEFAULT_VENV})")
            p.add_argument("--install", action="store_true", help="create the venv and install AgileRL into it")
        if name in ("ours", "agilerl"):
            p.add_argument("--out", default=None, help="also write the result row to this JSON file")
        else:
            p.add_argument("--results", default=RESULT_FILE, help="the results file")
    args = parser.parse_args(argv)
    for option in ("steps", "eval_episodes", "n_envs", "agilerl_n_envs"):
        if getattr(args, option, 1) < 1:
            parser.error(f"--{option.replace('_', '-')} must be positive")
    if args.learning_starts < 0:
        parser.error("--learning-starts must be >= 0")
    return args


def common_argv(args: argparse.Namespace) -> list[str]:
    return [
        "--steps",
        str(args.steps),
        "--seed",
        str(args.seed),
        "--eval-episodes",
        str(args.eval_episodes),
        "--learning-starts",
        str(args.learning_starts),
    ]


def finish_side(row: dict[str, Any], out: str | None) -> int:
    print(markdown_table([row]))
    if out is not None:
        with open(out, "w") as f:
            json.dump(row, f, indent=1)
    return 0


def run_side(python: str, argv: list[str]) -> dict[str, Any] | None:
    """Run one side of ``both`` in a new process of ``python``; its row, or None when it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "row.json")
        if subprocess.run([python, os.path.abspath(__file__), *argv, "--out", out], check=False).returncode != 0:
            return None
        with open(out) as f:
            return json.load(f)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "ours":
        row = run_ours(args.steps, args.seed, args.n_envs, args.eval_episodes, args.learning_starts)
        return finish_side(row, args.out)

    if args.command == "agilerl":
        python = agilerl_python(args.venv, args.install)
        if python is None:
            return 2
        if python != sys.executable:
            rerun = [python, os.path.abspath(__file__), "agilerl", *common_argv(args)]
            rerun += ["--agilerl-n-envs", str(args.agilerl_n_envs), "--venv", args.venv or DEFAULT_VENV]
            rerun += ["--out", args.out] if args.out else []
            return subprocess.run(rerun, env={**os.environ, REEXEC_MARK: "1"}, check=False).returncode
        row = run_agilerl(args.steps, args.seed, args.agilerl_n_envs, args.eval_episodes, args.learning_starts)
        return finish_side(row, args.out)

    # both: each side in a new process, ours first
    ours = run_side(sys.executable, ["ours", *common_argv(args), "--n-envs", str(args.n_envs)])
    agilerl_argv = ["agilerl", *common_argv(args), "--agilerl-n-envs", str(args.agilerl_n_envs)]
    agilerl_argv += (["--venv", args.venv] if args.venv else []) + (["--install"] if args.install else [])
    theirs = run_side(sys.executable, agilerl_argv)
    rows = [row for row in (ours, theirs) if row is not None]
    if rows:
        os.makedirs(os.path.dirname(os.path.abspath(args.results)), exist_ok=True)
        old: dict[str, Any] = {}
        if os.path.exists(args.results):
            with open(args.results) as f:
                old = json.load(f)
        data = {"task": TASK, "settings": settings(), "rows": merge_rows(old.get("rows", []), rows)}
        tmp = f"{args.results}.tmp"
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, args.results)
        print(f"\n{markdown_table(rows)}\n\nwritten to {args.results}")
    return 0 if len(rows) == 2 else 1


if __name__ == "__main__":
    sys.exit(main())

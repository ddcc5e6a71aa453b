"""Environments: the thesis tasks on mpe2, every mpe2 task, own tasks (``register_task``), and the SB3 adapter."""

from sb3_marl.envs.adapter import MultiAgentEnv, get_agent_spec, get_max_episode_steps
from sb3_marl.envs.agents import AgentSpec
from sb3_marl.envs.particle_tasks import ParticleTaskEnv
from sb3_marl.envs.registry import (
    MPE2_RENAMED,
    MPE2_TASKS,
    MPE2_VERSION,
    THESIS_TASKS,
    is_entry_point,
    is_known_task,
    known_tasks,
    make_parallel_env,
    mpe2_task,
    register_task,
    task_factory,
    unknown_task_message,
)
from sb3_marl.envs.vec_env import BACKENDS, make_vec_env

__all__ = [
    "BACKENDS",
    "AgentSpec",
    "get_agent_spec",
    "get_max_episode_steps",
    "MPE2_RENAMED",
    "MPE2_TASKS",
    "MPE2_VERSION",
    "THESIS_TASKS",
    "MultiAgentEnv",
    "ParticleTaskEnv",
    "is_entry_point",
    "is_known_task",
    "known_tasks",
    "make_parallel_env",
    "make_vec_env",
    "mpe2_task",
    "register_task",
    "task_factory",
    "unknown_task_message",
]

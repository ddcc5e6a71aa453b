"""One update round's cost of the library on ``PYTHONPATH`` (this checkout, or an old one such as the per-agent
networks of ``throughput.NAIVE_REF``), for ``benchmarks/throughput.py updates``: it imports only what every version
of the library has, and prints its rows as one line of JSON.

    PYTHONPATH=<checkout> python benchmarks/update_round_cost.py THREADS TASKS REPEATS [DEVICE]
"""

from __future__ import annotations

import json
import sys
import time

import torch as th


def main(threads: int, tasks: list[str], repeats: int, device: str = "cpu") -> list[dict]:
    th.set_num_threads(threads)
    sync = th.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    from sb3_marl import MADDPG, RecMADDPG

    try:
        from sb3_marl.common.utils import keep_freed_memory

        keep_freed_memory()
    except ImportError:  # a library from before it existed
        pass
    rows = []
    for cls, policy in ((MADDPG, "MlpPolicy"), (RecMADDPG, "MlpLstm")):
        for task in tasks:
            model = cls(policy, task, seed=0, use_agent_models=True, device=device)
            model.learn(model.learning_starts)
            model.train(1, model.batch_size)
            sync()
            start = time.perf_counter()
            for _ in range(repeats):
                model.train(1, model.batch_size)
            sync()
            total = (time.perf_counter() - start) / repeats * 1000
            start = time.perf_counter()
            for _ in range(repeats):
                model._train_agent_models()
            sync()
            models = (time.perf_counter() - start) / repeats * 1000
            rows.append({"algo": cls.__name__, "task": task, "round_ms": total, "agent_models_ms": models})
    return rows


if __name__ == "__main__":
    args = sys.argv[1:]
    print(json.dumps(main(int(args[0]), args[1].split(","), int(args[2]), *args[3:4])))

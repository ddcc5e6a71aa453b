"""What a zoo run prints: a log table every ``--log-interval`` env steps, one line per evaluation, and progress (a
bar with ETA on a terminal, plain lines when the output is piped to a file).

TensorBoard still gets every value SB3 logs; only the console is thinned.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HumanOutputFormat


class EnvStepTableOutput(HumanOutputFormat):
    """SB3's stdout table at most once per ``interval`` env steps (the ``step`` SB3 dumps with), at the first
    dump of the rollout statistics past each multiple, showing the latest value of every key logged since the
    last table.

    :param interval: env steps between two tables
    :param file: where the tables go
    """

    def __init__(self, interval: int, file: TextIO | None = None) -> None:
        super().__init__(file or sys.stdout)
        self.interval = int(interval)
        self._next = self.interval
        self._latest: dict[str, Any] = {}
        self._excluded: dict[str, tuple[str, ...]] = {}
        self._printed_step = -1

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        self._latest.update(key_values)
        self._excluded.update(key_excluded)
        # a table when SB3's rollout statistics come (they carry the step count), the evaluation's values with them
        if step < self._next or "time/total_timesteps" not in key_values:
            return
        self._next = (step // self.interval + 1) * self.interval
        self._table(step)

    def _table(self, step: int) -> None:
        super().write(dict(sorted(self._latest.items())), self._excluded, step)
        self._latest, self._printed_step = {}, step

    def finish(self, step: int) -> None:
        """The last table of a run, unless one was printed at this step already."""
        if self._latest and step > self._printed_step:
            self._table(step)


def _clock(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class ConsoleProgress(BaseCallback):
    """Progress over the whole run (which the zoo trains in several ``learn`` calls): a tqdm bar with ETA on a
    terminal, else a plain line every ``interval`` env steps; and one line per evaluation of ``eval_callback``.

    :param total: env steps of the run
    :param interval: env steps between two plain lines
    :param eval_callback: the run's :class:`~sb3_marl.common.callbacks.EnvStepEvalCallback` (or None)
    :param bar: draw a bar (default: when the output is a terminal)
    :param file: where the lines go
    """

    def __init__(
        self,
        total: int,
        interval: int,
        eval_callback: Any = None,
        bar: bool | None = None,
        file: TextIO | None = None,
    ) -> None:
        super().__init__()
        self.total, self.interval, self.eval_callback = int(total), int(interval), eval_callback
        self.file = file or sys.stdout
        self.use_bar = self.file.isatty() if bar is None else bar
        self.bar = None
        self._start_time = self._start_steps = None
        self._next_line = None
        self._evals_seen = 0

    def _on_training_start(self) -> None:
        if self._start_time is None:
            self._start_time, self._start_steps = time.time(), self.model.num_timesteps
            self._next_line = (self.model.num_timesteps // self.interval + 1) * self.interval
            if self.eval_callback is not None:
                self._evals_seen = len(self.eval_callback.evaluations_timesteps)
        if self.use_bar and self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                initial=min(self.model.num_timesteps, self.total),
                unit=" env steps",
                file=self.file,
                dynamic_ncols=True,
            )

    def _rate_and_eta(self) -> tuple[float, str]:
        done = self.model.num_timesteps - self._start_steps
        elapsed = max(time.time() - self._start_time, 1e-9)
        rate = done / elapsed
        eta = _clock((self.total - self.model.num_timesteps) / rate) if rate > 0 else "?"
        return rate, eta

    def _print(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text, file=self.file)
        else:
            print(text, file=self.file, flush=True)

    def _on_step(self) -> bool:
        steps = min(self.model.num_timesteps, self.total)
        if self.eval_callback is not None and len(self.eval_callback.evaluations_timesteps) > self._evals_seen:
            self._evals_seen = len(self.eval_callback.evaluations_timesteps)
            self._print(
                f"eval at {self.eval_callback.evaluations_timesteps[-1]:,} env steps: success rate "
                f"{self.eval_callback.last_success_rate:.2f}, mean return {self.eval_callback.last_mean_reward:.2f}"
            )
        if self.bar is not None:
            self.bar.update(steps - self.bar.n)
        elif steps >= self._next_line:
            self._next_line = (steps // self.interval + 1) * self.interval
            rate, eta = self._rate_and_eta()
            share = 100 * steps / self.total
            self._print(f"{steps:,}/{self.total:,} env steps ({share:.1f}%), {rate:,.0f} env steps/s, ETA {eta}")
        return True

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

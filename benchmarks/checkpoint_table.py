"""docs/zoo.md's checkpoint table from benchmarks/results/checkpoint_size.json (``python benchmarks/checkpoint_size.py``
writes it): ``python benchmarks/checkpoint_table.py`` prints the table."""

from __future__ import annotations

import json
import os
import sys

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "checkpoint_size.json")


def table(data: dict) -> str:
    m = data["machine"]
    lines = [
        "| algo | env steps | buffer before (MB) | write before (s) | buffer after (MB) | "
        "whole checkpoint after (MB) | write after (s) | verify + load (s) | commit | machine |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in data["rows"]:
        lines.append(
            f"| {r['algo']} | {r['env_steps']:,} | {r['before_buffer_bytes'] / 1e6:,.1f} | {r['before_write_s']} | "
            f"{r['after_buffer_bytes'] / 1e6:,.1f} | {r['after_checkpoint_bytes'] / 1e6:,.1f} | {r['after_write_s']} | "
            f"{r['after_verify_and_load_s']} | `{data['commit']}` | "
            f"{m['cpu']}, {m['cores']} cores, torch {m['torch']} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    with open(RESULTS) as f:
        print(table(json.load(f)))
    sys.exit(0)

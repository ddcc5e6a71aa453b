"""docs/benchmarks.md and docs/zoo.md: their tables are what benchmarks/tables.py makes of the results files."""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import tables  # noqa: E402


def test_every_table_of_the_docs_matches_its_results():
    stale = {os.path.basename(path): tables.update(path, check=True) for path in tables.DOCS}
    assert not any(stale.values()), f"run `python benchmarks/tables.py`: {stale}"


def test_every_marked_table_is_known_and_every_known_table_is_in_a_doc():
    marked = []
    for path in tables.DOCS:
        with open(path) as f:
            marked += [m["name"] for m in tables.BLOCK.finditer(f.read())]
    assert sorted(marked) == sorted(tables.TABLES)  # each table once, none left out


def test_a_stale_table_is_rewritten_and_reported(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n<!-- table: memory -->\n| old |\n<!-- /table -->\nafter\n")
    assert tables.update(str(doc), check=True) == ["memory"]
    assert "| old |" in doc.read_text()  # --check writes nothing
    assert tables.update(str(doc)) == ["memory"]
    text = doc.read_text()
    assert text.startswith("intro\n<!-- table: memory -->\n```bash\npython benchmarks/memory.py\n```")
    assert "| MADDPG 1M transitions | spread | none | 975,000 | 0.47 |" in text and text.endswith(
        "<!-- /table -->\nafter\n"
    )
    assert tables.update(str(doc), check=True) == []


def test_an_unknown_table_name_is_reported(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- table: nope -->\n<!-- /table -->\n")
    with pytest.raises(SystemExit, match="unknown table 'nope'"):
        tables.update(str(doc))


def test_cells_of_commits_and_machines():
    assert tables.commit_text("cb880dc+changes (the commit that adds it)") == "`cb880dc`+changes"
    assert tables.commit_text("<=1c607cd") == "<= `1c607cd`"
    assert tables.commit_text(None) == "not recorded"
    line = "Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores, Linux-6.18, Python 3.11.7, torch 2.13.0+cpu"
    assert tables.machine_text(line) == "Intel Xeon @ 2.00GHz, 2 cores, torch 2.13.0+cpu"
    assert (
        tables.machine_text({"cpu": "AMD EPYC", "cores": 2, "torch": "2.13.0+cpu"})
        == "AMD EPYC, 2 cores, torch 2.13.0+cpu"
    )


def test_a_learning_row_is_one_commands_seeds_its_tag_in_the_label():
    run = {"algo": "maddpg", "task": "reference", "other_act_tau": 5.0, "no_observed_actions": False}
    assert tables.result_tag("r/learning_maddpg_reference_act5_recheck_s1.json", run) == "_recheck"
    assert tables.result_tag("r/learning_maddpg_reference_act5_s12.json", run) == ""
    assert tables.result_tag("r/learning_maddpg_reference_noact_s0.json", run) == ""  # not its settings' name
    labels = [g["setting"] for g in tables.learning_groups()]
    assert len(labels) == len(set(labels))
    rows = {g["setting"]: g for g in tables.learning_groups()}
    recheck = rows["Rec-MADDPG, speaker_listener, 32 env copies, `--tag _recheck`"]
    assert [r["seed"] for r in recheck["runs"]] == [0, 1]  # the old partial seed 2 has a row of its own

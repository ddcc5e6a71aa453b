"""The thesis code's items one at a time (``thesis_code_compat`` as a list of names): each item alone switches only
the choice it names from the text's to the code's, the whole list is ``True``, a wrong name is one message."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
import yaml
from test_method import coded_buffer

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.common.buffers import FreshNoiseDraws, NoiseDraws
from sb3_marl.common.observation_model import ActionSimplices, WholeActionSimplex
from sb3_marl.common.thesis_code_items import GROUPS, ITEMS, REC_ITEMS, algorithm_items, select_items
from sb3_marl.envs import MultiAgentEnv, make_parallel_env
from sb3_marl.maddpg.semantics import ThesisSemantics
from sb3_marl.rec_maddpg.recurrent import RecurrentCritic, RecurrentCritics
from sb3_marl.rec_maddpg.semantics import RecThesisSemantics

LENGTHS = [25, 4, 10, 7, 5, 25]


def trained_recurrent_critics(n: int = 2, in_dim: int = 6) -> RecurrentCritics:
    """Recurrent critics with random weights and initial states away from zero (fresh ones start at h0 = 0, where
    rerunning from h0 and branching from the episode's first state agree)."""
    th.manual_seed(1)
    critics = RecurrentCritics([RecurrentCritic(in_dim, hidden_dim=8) for _ in range(n)])
    for critic in critics:
        with th.no_grad():
            for p in critic.parameters():
                p.normal_(0.0, 0.5)
    return critics


def choices(semantics: ThesisSemantics) -> dict[str, object]:
    """What every choice of ``semantics`` gives on fixed inputs, keyed by the item that switches it. The samplers
    draw from buffers seeded alike, so equal rules give equal draws."""
    spec = MultiAgentEnv(make_parallel_env("reference")).agent_spec  # 2 sub-spaces an agent: sum != mean
    out: dict[str, object] = {
        "actor_first": semantics.update_order(),
        "episode_sampling": semantics.sample_transitions(coded_buffer(LENGTHS), 500).obs[0][:, 0].numpy(),
        "model_window_episodes": semantics.sample_model_round(coded_buffer(LENGTHS), 3, 200, 3).obs[0][:, 0].numpy(),
        "model_temperature_one": semantics.model_temperature(0.5),
        "model_loss_mean": semantics.model_loss_scale(spec, 1),
        "first_model_only": tuple(semantics.model_pairs(3)),
        "whole_action_noise": semantics.action_simplices,
        "redraw_noise": semantics.noise_draws,
        "tasks": (semantics.task_kwargs("spread"), semantics.task_kwargs("simple_spread_v3")),
    }
    if semantics.recurrent:
        episodes = semantics.sample_episodes(coded_buffer(LENGTHS), 3)
        g = th.Generator().manual_seed(3)
        x, mask = th.randn(2, 3, 7, 1, generator=g), (th.arange(7)[None, :, None] < th.tensor([7, 4, 2])[:, None, None])
        means = tuple(semantics.loss_mean(x, mask.float(), term).numpy() for term in ("critic", "actor_q", "actor_reg"))
        out["loss_padding"] = (*means, tuple(episodes.obs[0].shape))
        critics = trained_recurrent_critics()
        g = th.Generator().manual_seed(2)
        stored, nxt = th.randn(2, 2, 4, 7, 6, generator=g)
        out["target_from_h0"] = semantics.target_q_next(critics, stored, nxt).detach().numpy()
        out["actor_rerun_detached"] = semantics.q_own_action(critics, stored, nxt).detach().numpy()
    return out


def same(a: object, b: object) -> bool:
    if isinstance(a, tuple) and a and isinstance(a[0], np.ndarray):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, NoiseDraws):
        return type(a) is type(b)
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b))
    return a == b


@pytest.mark.parametrize("semantics_class", [ThesisSemantics, RecThesisSemantics])
def test_each_item_alone_changes_only_what_it_names(semantics_class):
    text, code = choices(semantics_class.of(False)), choices(semantics_class.of(True))
    items = algorithm_items(semantics_class.recurrent)
    assert set(text) == set(items)  # every item has its choice here
    for item in items:
        assert not same(text[item], code[item]), f"{item}: the text and the code agree here, the test shows nothing"
        alone = choices(semantics_class.of([item]))
        for other in items:
            want = code if other == item else text
            assert same(alone[other], want[other]), f"{item} alone changed {other}" if other != item else item
    # the full list, by items or by groups, is True
    assert choices(semantics_class.of(list(items))).keys() == code.keys()
    for selection in (list(items), list(GROUPS), ",".join(GROUPS)):
        got = choices(semantics_class.of(selection))
        assert all(same(got[k], code[k]) for k in items)
        assert semantics_class.of(selection).selection is True


def test_groups_and_what_a_model_records():
    assert select_items(["noise"], recurrent=False) == {"whole_action_noise", "redraw_noise"}
    assert select_items("tasks", recurrent=True) == {"tasks"}
    everything = set(ITEMS) | set(REC_ITEMS)
    assert select_items(["noise", "algorithm"], recurrent=True) == everything - {"tasks"}
    assert select_items(["noise", "algorithm"], recurrent=False) == set(ITEMS) - {"tasks"}
    assert set().union(*map(set, GROUPS.values())) == everything  # every item is in one group
    assert sum(len(g) for g in GROUPS.values()) == len(everything)
    assert ThesisSemantics.of("tasks, noise").selection == ["redraw_noise", "whole_action_noise", "tasks"]
    assert ThesisSemantics.of([]).selection is False


@pytest.mark.parametrize(
    "value, message",
    [
        ("noise,foo", "unknown name 'foo'"),
        (["target_from_h0"], "'target_from_h0' (an item of Rec-MADDPG only)"),
        (3, "must be True (all of them), False (none), or a name or list of names"),
    ],
)
def test_a_wrong_selection_is_one_message_with_the_accepted_names(value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")) as info:
        MADDPG("MlpPolicy", "spread", n_envs=1, thesis_code_compat=value)
    assert "first_model_only" in str(info.value) and "algorithm" in str(info.value)
    assert "actor_rerun_detached" not in str(info.value)  # MADDPG's names only
    with pytest.raises(ValueError, match="actor_rerun_detached"):
        RecMADDPG("MlpLstm", "spread", n_envs=1, thesis_code_compat=["noise", "bar"])


@pytest.mark.parametrize("algo, policy", [(MADDPG, "MlpPolicy"), (RecMADDPG, "MlpLstm")])
def test_a_model_wires_each_item_where_it_acts_and_keeps_it_through_save_and_load(algo, policy, tmp_path):
    for selection in ([], ["tasks"], ["whole_action_noise"], ["redraw_noise"], ["first_model_only"], True):
        model = algo(policy, "spread", n_envs=1, thesis_code_compat=selection, use_agent_models=True, seed=0)
        items = select_items(selection, algo is RecMADDPG)
        assert model.get_env().thesis_code is ("tasks" in items)
        simplices = WholeActionSimplex if "whole_action_noise" in items else ActionSimplices
        assert type(model.observation_model.simplices) is simplices
        assert type(model.replay_buffer.noise_draws) is (FreshNoiseDraws if "redraw_noise" in items else NoiseDraws)
        assert len(model._model_pairs()) == (3 if "first_model_only" in items else 6)
        model.save(tmp_path / "m")
        loaded = algo.load(tmp_path / "m", env="spread")
        assert loaded.semantics.items == items and loaded.thesis_code_compat == model.thesis_code_compat
        assert loaded.get_env().thesis_code is ("tasks" in items)


def test_recurrent_actors_run_with_a_selection_but_not_with_the_whole_code():
    model = RecMADDPG(
        "MlpLstm", "spread", n_envs=1, thesis_code_compat=["noise"], policy_kwargs={"recurrent_actor": True}
    )
    assert model.policy.recurrent_actor
    with pytest.raises(ValueError, match="the thesis code has no recurrent actors"):
        RecMADDPG("MlpLstm", "spread", n_envs=1, thesis_code_compat=True, policy_kwargs={"recurrent_actor": True})


def test_the_zoo_takes_and_records_a_selection(tmp_path, capsys):
    from sb3_marl.zoo.cli import main

    argv = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "200", "--n-envs", "2", "--eval-freq", "100"]
    argv += ["--eval-episodes", "2", "-f", str(tmp_path), "--run-name", "r", "-v", "0"]
    assert main([*argv, "-params", "learning_starts:100", "-params", "thesis_code_compat:[noise,tasks]"]) == 0
    run = yaml.safe_load(open(tmp_path / "maddpg" / "r" / "run.yml"))
    assert run["hyperparams"]["thesis_code_compat"] == ["noise", "tasks"] and run["env_kwargs"]["thesis_code"]
    assert run["hyperparams"]["learning_starts"] == 100  # two -params flags both count
    config = yaml.safe_load(open(tmp_path / "maddpg" / "r" / "speaker_listener" / "config.yml"))
    assert config["thesis_code_compat"] == ["redraw_noise", "whole_action_noise", "tasks"]  # what the model runs
    capsys.readouterr()
    assert main([*argv[:-4], "-params", "thesis_code_compat:[noise,target_from_h0]"]) == 2
    err = capsys.readouterr().err
    assert "unknown name 'target_from_h0' (an item of Rec-MADDPG only)" in err and "Traceback" not in err


def test_the_sweep_runs_an_axis_of_selections_and_records_it(tmp_path):
    import argparse

    from sb3_marl.zoo import sweep

    parser = sweep.build_parser()
    grid_file = tmp_path / "grid.yml"
    grid_file.write_text(
        "groups:\n  - {tasks: [reference], algos: [maddpg], seeds: [0], other_act_tau: [5], skip_no_noise: true,\n"
        "     thesis_code_compat: [[tasks], [noise, algorithm], true]}\n"
    )
    spec = sweep.grid_from_file(str(grid_file), parser)
    defaults = {k: parser.get_default(k) for k in sweep.GRID_KEYS}
    cells = sweep.cells_of(argparse.Namespace(**{**defaults, **spec["groups"][0]}), parser)
    assert [c.name for c in cells] == [
        "reference_act5_code-tasks_s0",
        "reference_act5_code-noise+algorithm_s0",
        "reference_act5_code-all_s0",
    ]
    assert cells[1].zoo_args()[-2:] == ["-params", "thesis_code_compat:[noise, algorithm]"]
    assert cells[2].zoo_args()[-1] == "thesis_code_compat:true"
    flags = sweep.cells_of(
        argparse.Namespace(
            **{**defaults, "tasks": "spread", "algos": "maddpg", "thesis_code_compat": "tasks;noise,algorithm"}
        ),
        parser,
    )
    assert [c.compat_label for c in flags] == ["tasks", "noise+algorithm"]
    for cell in cells:
        cell.results.update(run_dir=cell.run_dir(str(tmp_path)), status="finished")
    sweep.write_results(cells, str(tmp_path / "r.csv"))
    rows = sweep.read_results(str(tmp_path / "r.csv"))
    assert [r["thesis_code_compat"] for r in rows] == ["tasks", "noise+algorithm", "all"]
    with pytest.raises(SystemExit):
        sweep.cells_of(
            argparse.Namespace(**{**defaults, "algos": "maddpg", "thesis_code_compat": "target_from_h0"}), parser
        )


def test_every_row_of_the_deviations_tables_has_its_name():
    import pathlib

    text = (pathlib.Path(__file__).parents[1] / "docs" / "deviations.md").read_text()
    names = {}
    for table in ("## Algorithm", "## Tasks"):
        section = text.split(table, 1)[1].split("\n## ", 1)[0].splitlines()
        start = next(k for k, line in enumerate(section) if line.startswith("| name |"))
        rows = []
        for line in section[start + 2 :]:  # the rows under the header line, to the table's end
            if not line.startswith("|"):
                break
            rows.append(line)
        for row in rows:
            name = row.split("|")[1].strip()
            names[row.split("|")[2].strip()] = name
            if table == "## Algorithm" or "*switched*" in row:
                assert name.split()[0].strip("`") in {*ITEMS, *REC_ITEMS}, row[:80]
    algorithm_rows = [n.split()[0].strip("`") for k, n in names.items() if n != "-" and n != "`tasks`"]
    assert sorted(algorithm_rows) == sorted(set(ITEMS) - {"tasks"} | set(REC_ITEMS))  # one row per item


def test_the_report_treats_a_selection_as_an_arm_with_its_welch_test(tmp_path):
    from scipy.stats import ttest_ind

    from sb3_marl.zoo import report, sweep

    finals = {None: [0.3, 0.5, 0.4], ("tasks",): [0.0, 0.02, 0.04]}
    cells = []
    for compat, values in finals.items():
        for seed, value in enumerate(values):
            cell = sweep.Cell("reference", "maddpg", "act", 5.0, seed, code_items=list(compat or []) or None)
            run_dir = cell.run_dir(str(tmp_path))
            (tmp_path / "maddpg" / cell.name).mkdir(parents=True)
            np.savez(
                f"{run_dir}/evaluations.npz",
                timesteps=np.array([1000, 2000]),
                results=np.full((2, 2), -10.0 * value),
                successes=np.array([[0.0, 0.0], [value, value]]),
                ep_lengths=np.ones((2, 2)),
            )
            cell.results.update(run_dir=run_dir, status="finished")
            cells.append(cell)
    sweep.write_results(cells, str(tmp_path / sweep.RESULTS_FILE))
    rows = {r["algo"]: r for r in report.summarize(report.load_runs(str(tmp_path)))}
    assert set(rows) == {"maddpg", "maddpg (code: tasks)"}
    want = ttest_ind(finals[("tasks",)], finals[None], equal_var=False).pvalue
    assert rows["maddpg (code: tasks)"]["p_final_success_vs_maddpg"] == pytest.approx(want)
    assert rows["maddpg (code: tasks)"]["final_success"] == pytest.approx(0.02)
    report.write_tables(list(rows.values()), str(tmp_path))
    text = (tmp_path / "report.md").read_text()
    assert "last-10 success is the mean success rate of each run's last 10 evaluations" in text
    assert "| maddpg (code: tasks) | 3 |" in text and f"| {want:.3g} |" in text  # p against maddpg, on its row

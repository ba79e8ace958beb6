"""`fvla analyze views` (fvla_rl/analysis/views_cli.py) on the tiny store of tests/analysis/conftest.py: a policy whose
view encoders are cut off from its output reads ``x1.00`` for swapped views, one that reads its views does not."""

import json

import torch

from fvla_rl.analysis import views_cli
from tests.analysis.conftest import EPISODES


def _reference(path, store, blind: bool, goal_blind: bool = False, goal_gain: float = 1.0):
    from fvla_rl.data.stats import store_statistics
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.normalizer import Normalizer
    from fvla_rl.models.policy import FutureVLAPolicy
    from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet

    torch.manual_seed(0)
    # the store's proprio, as `fvla reference` sizes it
    width = EpisodeStore.open(store).meta.row_schema["proprio"][0][-1]
    net = ReferencePolicyNet(
        ReferenceConfig(
            channels=[8, 8], view_features=16, width=32, layers=1, horizon=8, resolution=32, proprio_dim=width
        )
    )
    with torch.no_grad():
        if blind:  # the first MLP layer ignores the view features: only proprio reaches the chunk
            net.mlp[0].weight[:, : 2 * 16] = 0.0
        else:  # the view features weigh on the chunk (at random init they may hardly move it)
            net.mlp[0].weight[:, : 2 * 16] *= 20.0
        from fvla_rl.envs.maniskill import PROPRIO_FIELDS

        start, stop = PROPRIO_FIELDS["goal_pos"]
        # goal_blind: the goal slot of the proprio does not reach the chunk; goal_gain: it weighs that much more
        net.mlp[0].weight[:, 2 * 16 + start : 2 * 16 + stop] *= 0.0 if goal_blind else goal_gain
    FutureVLAPolicy(net.eval(), Normalizer.from_stats(**store_statistics(EpisodeStore.open(store), "quantile"))).save(
        path
    )
    return path


def test_swapped_views_leave_a_blind_policy_unchanged_and_move_one_that_looks(models, tmp_path, capsys):
    store = models[0]
    blind, looks = _reference(tmp_path / "blind", store, True), _reference(tmp_path / "looks", store, False)
    code = views_cli.main(
        [
            str(blind),
            str(looks),
            "--store",
            str(store),
            "--labels",
            "blind,looks",
            "--holdout-fraction",
            "0.5",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0
    rows = json.loads((tmp_path / "out" / "views.json").read_text())["policies"]
    assert rows["blind"]["views_ratio"] == 1.0 and rows["blind"]["windows"] > 0
    assert abs(rows["looks"]["views_ratio"] - 1.0) > 1e-3
    assert rows["blind"]["proprio_ratio"] != 1.0  # it does read its proprio
    assert "swapped views" in capsys.readouterr().out


def test_a_directory_that_is_no_policy_is_one_error_line(models, tmp_path, capsys):
    assert views_cli.main([str(tmp_path), "--store", str(models[0])]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_a_swapped_goal_leaves_a_goal_blind_policy_unchanged_and_moves_one_that_reads_it(models, tmp_path):
    store = models[0]
    blind = _reference(tmp_path / "blind", store, blind=False, goal_blind=True)
    reads = _reference(tmp_path / "reads", store, blind=False, goal_gain=10.0)
    out = tmp_path / "out"
    args = [str(blind), str(reads), "--store", str(store), "--labels", "blind,reads", "--holdout-fraction", "0.5"]
    assert views_cli.main([*args, "--out", str(out)]) == 0
    rows = json.loads((out / "views.json").read_text())["policies"]
    assert rows["blind"]["goal_windows"] == rows["blind"]["windows"] > 0  # random goals: every pair differs
    assert rows["blind"]["goal_ratio"] == 1.0 and abs(rows["reads"]["goal_ratio"] - 1.0) > 1e-3


def test_a_store_without_goal_fields_reports_no_goal_ratio(models, tmp_path):
    from fvla_rl.analysis.views_cli import view_reliance
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.policy import FutureVLAPolicy

    store = EpisodeStore.open(models[0])
    store.meta.proprio_fields = None  # as a store collected before the goal slot (read only here, never written)
    policy = FutureVLAPolicy.from_pretrained(_reference(tmp_path / "p", models[0], blind=False), execute_steps=4)
    row = view_reliance(policy, store, list(range(EPISODES)), stride=8, execute=4)
    assert row["goal_ratio"] is None and row["goal_windows"] == 0 and row["windows"] > 0

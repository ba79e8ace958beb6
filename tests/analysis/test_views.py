"""`fvla analyze views` (fvla_rl/analysis/views_cli.py) on the tiny store of tests/analysis/conftest.py: a policy whose
view encoders are cut off from its output reads ``x1.00`` for swapped views, one that reads its views does not."""

import json

import torch

from fvla_rl.analysis import views_cli


def _reference(path, store, blind: bool):
    from fvla_rl.data.stats import store_statistics
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.normalizer import Normalizer
    from fvla_rl.models.policy import FutureVLAPolicy
    from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet

    torch.manual_seed(0)
    width = EpisodeStore.open(store).meta.row_schema["proprio"][0][
        -1
    ]  # the store's proprio, as `fvla reference` sizes it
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

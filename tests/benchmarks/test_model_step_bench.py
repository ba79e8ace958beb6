import pytest


def test_sized_models_are_timed_beside_the_preset_with_their_ratio(capsys):
    from fvla_rl.benchmarks import model_step

    model_step.main(["--quick", "--batch", "2", "--head", "oft", "model.backbone.patch_size=16", "model.head_width=32"])
    out = capsys.readouterr().out
    assert "with model.backbone.patch_size=16 model.head_width=32" in out and "head oft" in out
    for line in (
        "student align step",
        "reference CNN step",
        "student step at the preset's sizes",
        "ratio sized / preset student",
    ):
        assert line in out, line


def test_an_override_that_is_not_a_size_is_refused():
    from fvla_rl.benchmarks import model_step

    with pytest.raises(SystemExit):
        model_step.main(["--quick", "lr=1"])

import json

import pytest
import torch

from fvla_rl.models.checkpoint import CheckpointError, read_config, save_model
from fvla_rl.models.jvpm import JVPModel
from fvla_rl.models.student import StudentVLA
from tests.models.conftest import jvpm


def test_a_rewrite_replaces_the_weights_and_leaves_one_weights_file(tmp_path):
    model = jvpm()
    model.save_pretrained(tmp_path)
    first = read_config(tmp_path)["weights"]
    with torch.no_grad():
        model.encoder.gate_logits.add_(1.0)
    model.save_pretrained(tmp_path)
    files = list(tmp_path.glob("model-*.safetensors"))
    assert len(files) == 1 and files[0].name != first
    torch.testing.assert_close(JVPModel.from_pretrained(tmp_path).encoder.gate_logits, model.encoder.gate_logits)


def test_missing_directory_and_wrong_kind_say_what_was_expected(tmp_path):
    with pytest.raises(CheckpointError, match="no fvla_rl model"):
        JVPModel.from_pretrained(tmp_path / "nope")
    jvpm().save_pretrained(tmp_path / "m")
    with pytest.raises(CheckpointError, match="holds a 'jvpm' model, expected a 'student'"):
        StudentVLA.from_pretrained(tmp_path / "m")


def test_weights_of_another_model_shape_are_refused_with_the_tensor_named(tmp_path):
    small = jvpm()
    small.save_pretrained(tmp_path)
    raw = json.loads((tmp_path / "config.json").read_text())
    raw["config"]["jvpm"]["encoder"]["width"] = 32  # a config that no longer matches the weights
    (tmp_path / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="another model shape"):
        JVPModel.from_pretrained(tmp_path)


def test_a_missing_weights_file_is_an_incomplete_directory(tmp_path):
    jvpm().save_pretrained(tmp_path)
    next(tmp_path.glob("model-*.safetensors")).unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        JVPModel.from_pretrained(tmp_path)


def test_config_json_is_the_commit_point(tmp_path, monkeypatch):
    model = jvpm()
    model.save_pretrained(tmp_path)
    before = (tmp_path / "config.json").read_text()
    import fvla_rl.models.checkpoint as ck

    def crash(*a, **k):
        raise KeyboardInterrupt  # killed after the new weights file, before the config is replaced

    monkeypatch.setattr(ck, "atomic_write_json", crash)
    with torch.no_grad():
        model.encoder.gate_logits.add_(1.0)
    with pytest.raises(KeyboardInterrupt):
        save_model(tmp_path, "jvpm", json.loads(before)["config"], model)
    assert (tmp_path / "config.json").read_text() == before
    JVPModel.from_pretrained(tmp_path)  # the old weights are still there and load

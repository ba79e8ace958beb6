"""keys.py is the one data contract; where TorchRL's VLA schema has a name, it is TorchRL's."""

from torchrl.data.vla import schema

from fvla_rl import keys


def test_keys_use_torchrl_vla_schema_names_where_they_exist():
    assert keys.INSTRUCTION == schema.INSTRUCTION_KEY
    assert keys.ACTION_CHUNK == schema.ACTION_CHUNK_KEY
    assert keys.ACTION == schema.ACTION_KEY


def test_every_key_is_unique():
    names = {k: v for k, v in vars(keys).items() if k.isupper() and k != "VIEWS"}
    assert len(set(names.values())) == len(names), names

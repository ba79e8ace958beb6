"""`fvla probe` on small synthetic stores whose privileged state is drawn into the frames."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta
from fvla_rl.envs.privileged import STATE_DIM, state_layout
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
from fvla_rl.stages.probe import format_probe_table, main, run_probe
from tests.conftest import synthetic_episode

R, LENGTH, EPISODES = 32, 12, 6


def square_episode(seed: int):
    """An episode whose 'cube' is a white 6x6 square at the state's cube (x, y), and a fixed random 'goal'."""
    g = torch.Generator().manual_seed(seed)
    ep = synthetic_episode(LENGTH, resolution=R, seed=seed)
    xy = torch.rand(2, generator=g) * 0.2 - 0.1 + torch.linspace(0, 0.05, LENGTH)[:, None]  # [L, 2] in metres
    state = torch.full((LENGTH, STATE_DIM), float("nan"))
    state[:, 0:7] = 0.0
    state[:, 7:9], state[:, 9], state[:, 10:14] = xy, 0.02, torch.tensor([1.0, 0, 0, 0])
    state[:, 14:21] = torch.cat([torch.rand(3, generator=g), torch.tensor([1.0, 0, 0, 0])])
    pixels = torch.full((LENGTH, 2, 3, R, R), 40, dtype=torch.uint8)
    px = ((xy + 0.15) / 0.35 * (R - 6)).round().long()
    for t in range(LENGTH):
        pixels[t, :, :, px[t, 1] : px[t, 1] + 6, px[t, 0] : px[t, 0] + 6] = 255
    ep.set(keys.PIXELS, pixels)
    ep.set(keys.PRIVILEGED_STATE, state)
    return ep


@pytest.fixture
def store(tmp_path):
    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=R, control_mode="pd_ee_delta_pose"))
    for i in range(EPISODES):
        s.append_episode(square_episode(i), task="PickCube-v1", seed=i, privileged_layout=state_layout("PickCube-v1"))
    return s


def test_probe_finds_the_cube_in_pixels_and_reports_every_feature_set(store, tmp_path):
    tok = build_tokenizer(TokenizerConfig("compact", allow_random=True, clip_frames=1, base_dim=8, decoder_base_dim=8))
    rep = run_probe(store, tok, [0, 1, 2, 3], [4, 5], stride=1, out=tmp_path)
    assert set(rep["r2_held_out"]) == {"tokens", "pixels", "random_vae"}
    assert rep["targets"] == ["tcp_pos", "cube_pos", "goal_pos"]
    assert rep["r2_held_out"]["pixels"]["cube_pos"] > 0.8  # the square's position is linear-ish in pixels
    assert rep["r2_held_out"]["pixels"]["goal_pos"] < 0.3  # the goal is not drawn: nothing to find
    assert rep["held_out_frames"] == 2 * LENGTH and rep["held_out_episodes"] == [4, 5]
    assert rep["feature_dims"]["tokens"] == 2 * (R // 16) ** 2 * 48
    assert (tmp_path / "probe.png").stat().st_size > 1000
    assert "cube_pos" in format_probe_table(rep).splitlines()[1]


def test_probe_of_a_store_without_state_is_a_clear_error(tmp_path, make_episode, capsys):
    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=R, control_mode="pd_ee_delta_pose"))
    s.append_episode(make_episode(6, resolution=R), task="PickCube-v1")
    s.append_episode(make_episode(6, resolution=R), task="PickCube-v1")
    tok = build_tokenizer(TokenizerConfig("compact", allow_random=True, clip_frames=1, base_dim=8, decoder_base_dim=8))
    with pytest.raises(StoreError, match="no 'privileged_state'"):
        run_probe(s, tok, [0], [1])
    assert main([str(tmp_path / "s")]) == 2
    assert "no 'privileged_state'" in capsys.readouterr().err


def test_cli_writes_the_table_with_the_fit_split(store, tmp_path, capsys):
    import torch

    vae_dir = tmp_path / "tok"
    torch.manual_seed(0)
    build_tokenizer(TokenizerConfig("compact", allow_random=True, base_dim=8, decoder_base_dim=8)).vae.save_pretrained(
        vae_dir
    )
    (vae_dir / "fit_report.json").write_text(json.dumps({"train_episodes": [0, 1, 2], "held_out_episodes": [3, 4, 5]}))
    assert main([str(store.path), "--tokenizer", str(vae_dir), "--stride", "3"]) == 0
    rep = json.loads((vae_dir / "probe.json").read_text())
    assert rep["held_out_episodes"] == [3, 4, 5] and rep["stride"] == 3
    assert "random_vae" in capsys.readouterr().out
    assert (
        main([str(store.path), "--tokenizer", str(vae_dir), "--holdout-fraction", "0.34", "--out", str(tmp_path / "o")])
        == 0
    )
    rep = json.loads((tmp_path / "o" / "probe.json").read_text())  # split_episodes' third, not the fit's split
    assert rep["held_out_episodes"] == [2, 5] and rep["train_episodes"] == [0, 1, 3, 4]

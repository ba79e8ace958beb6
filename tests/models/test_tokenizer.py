import pytest
import torch

from fvla_rl.models.tokenizer import (
    TokenizerConfig,
    VideoTokenizer,
    build_tokenizer,
    check_clip_frames,
    load_vae,
    wan_vae_config,
)


@pytest.fixture(scope="module")
def tokenizer():
    torch.manual_seed(0)
    return build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))


def clips(b=2, t=5, r=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, t, 2, 3, r, r), dtype=torch.uint8, generator=g)


def test_clip_tokens_and_first_frame_target_shapes(tokenizer):
    tokens, target = tokenizer(clips())
    # 2 views x 2 latent frames x (32/16)^2 = 16 tokens; target 2 x 1 x 4 = 8
    assert tokens.shape == (2, 16, 48) and target.shape == (2, 8, 48)


def test_token_order_is_view_major_then_time_then_space(tokenizer):
    x = clips()
    tokens, _ = tokenizer(x)
    video = tokenizer.to_unit_range(x[:, :, 1].permute(0, 2, 1, 3, 4))  # view 1: [B, 3, T, R, R]
    z1 = tokenizer.encode(video)  # [B, C, 2, 2, 2]
    torch.testing.assert_close(tokens[:, 8:], z1.flatten(2).transpose(1, 2))


def test_first_latent_frame_depends_on_first_frame_only(tokenizer):
    """Causality: the clip's first latent frame equals the encoding of frame 0 alone."""
    x = clips()
    video = tokenizer.to_unit_range(x[:, :, 0].permute(0, 2, 1, 3, 4))
    z_clip = tokenizer.encode(video)
    z_first = tokenizer.encode(video[:, :, :1])
    assert (z_clip[:, :, :1] - z_first).abs().max().item() == 0.0


def test_first_frame_target_equals_encoding_the_first_frame_alone(tokenizer):
    x = clips()
    _, target = tokenizer(x)
    first = tokenizer.to_unit_range(x[:, :1].permute(0, 2, 3, 1, 4, 5).reshape(4, 3, 1, 32, 32))
    torch.testing.assert_close(target, tokenizer.flatten(tokenizer.encode(first), 2), rtol=0, atol=0)


def test_last_frame_target_is_the_last_frame_encoded_alone():
    torch.manual_seed(0)
    tok = build_tokenizer(
        TokenizerConfig("compact", clip_frames=5, recon_frame="last", allow_random=True, base_dim=8, decoder_base_dim=8)
    )
    x = clips()
    _, target = tok(x)
    last = tok.to_unit_range(x[:, -1:].permute(0, 2, 3, 1, 4, 5).reshape(4, 3, 1, 32, 32))
    torch.testing.assert_close(target, tok.flatten(tok.encode(last), 2))


@pytest.mark.parametrize("frames", [4, 6, 16, 18])
def test_clip_length_must_be_4n_plus_1(frames):
    with pytest.raises(ValueError, match="4N\\+1"):
        check_clip_frames(frames)
    with pytest.raises(ValueError, match="4N\\+1"):
        TokenizerConfig(clip_frames=frames)


def test_tokenizer_rejects_a_clip_of_the_wrong_length(tokenizer):
    with pytest.raises(ValueError, match="4N\\+1"):
        tokenizer(clips(t=6))


def test_tokenizer_stays_frozen_in_train_mode(tokenizer):
    tokenizer.train()
    assert not tokenizer.vae.training and not any(p.requires_grad for p in tokenizer.parameters())


def test_latents_are_normalised_with_config_mean_and_std():
    torch.manual_seed(0)
    from diffusers import AutoencoderKLWan

    cfg = wan_vae_config("compact", 8, 8, 1)
    cfg["latents_mean"] = [0.5] * 48
    cfg["latents_std"] = [2.0] * 48
    vae = AutoencoderKLWan(**cfg)
    tok = VideoTokenizer(vae, clip_frames=1)
    x = torch.rand(1, 3, 1, 32, 32) * 2 - 1
    raw = vae.encode(x).latent_dist.mode()
    torch.testing.assert_close(tok.encode(x), (raw - 0.5) / 2.0)


def test_wan22_preset_matches_the_published_geometry():
    cfg = wan_vae_config("wan2.2")
    assert (
        cfg["z_dim"],
        cfg["base_dim"],
        cfg["decoder_base_dim"],
        cfg["patch_size"],
        cfg["scale_factor_spatial"],
        cfg["scale_factor_temporal"],
    ) == (48, 160, 256, 2, 16, 4)


def test_missing_wan22_weights_error_names_what_to_download(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError, match="Wan-AI/Wan2.2-TI2V-5B-Diffusers"):
        load_vae(None, "wan2.2")
    with pytest.raises(FileNotFoundError, match="huggingface-cli download"):
        load_vae(tmp_path / "nowhere", "wan2.2")


def test_tokenizer_round_trips_through_diffusers_format(tokenizer, tmp_path):
    tokenizer.vae.save_pretrained(tmp_path / "vae")
    again = build_tokenizer(
        TokenizerConfig("compact", pretrained_path=str(tmp_path), clip_frames=5)
    )  # pipeline-style parent dir
    x = clips()
    torch.testing.assert_close(again(x), tokenizer(x), rtol=0, atol=0)
    assert again.fingerprint() == tokenizer.fingerprint()


def test_fingerprint_changes_with_weights_and_options(tokenizer):
    fp = tokenizer.fingerprint()
    other = VideoTokenizer(tokenizer.vae, clip_frames=5, recon_frame="last")
    assert other.fingerprint() != fp and other.weights_fingerprint() == tokenizer.weights_fingerprint()
    torch.manual_seed(1)
    reseeded = build_tokenizer(
        TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)
    )
    assert reseeded.weights_fingerprint() != tokenizer.weights_fingerprint()


def test_fingerprint_hashes_the_weights_once_and_sees_in_place_edits(monkeypatch):
    torch.manual_seed(0)
    tok = build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))
    import hashlib

    calls = []
    real = hashlib.sha256
    monkeypatch.setattr(hashlib, "sha256", lambda *a: calls.append(1) or real(*a))
    fp = tok.fingerprint()
    for _ in range(4):
        assert tok.fingerprint() == fp
    weight_hashes = len(calls) - 5  # one sha256 of the options per call
    assert weight_hashes == 1
    with torch.no_grad():
        next(tok.vae.parameters()).add_(1.0)  # in place: same storage, new version
    assert tok.fingerprint() != fp
    tok.vae.load_state_dict(
        build_tokenizer(
            TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)
        ).vae.state_dict()
    )
    assert tok.fingerprint() != fp  # another random init loaded into the same tensors


def test_build_tokenizer_takes_its_config():
    torch.manual_seed(0)
    tok = build_tokenizer(
        TokenizerConfig(
            "compact",
            clip_frames=9,
            recon_frame="last",
            num_views=1,
            allow_random=True,
            base_dim=8,
            decoder_base_dim=8,
            num_res_blocks=2,
        )
    )
    assert (tok.clip_frames, tok.recon_frame, tok.num_views) == (9, "last", 1)
    assert (tok.vae.config.base_dim, tok.vae.config.num_res_blocks) == (8, 2)
    with pytest.raises(ValueError, match="recon_frame"):
        TokenizerConfig(recon_frame="middle")


def test_per_frame_encoding_is_every_frame_encoded_alone_in_clip_order(tokenizer):
    """Table 12: ``per_frame`` gives T latent frames per view, each the frame's own encoding; by causality its first
    equals the clip encoding's; its last-frame target is the last frame alone; it keys another latent cache."""
    from fvla_rl.models.gating import TokenLayout
    from fvla_rl.models.tokenizer import temporal_factor

    per_frame = VideoTokenizer(tokenizer.vae, clip_frames=5, recon_frame="last", encoding="per_frame")
    x = clips()
    tokens, target = per_frame(x)
    assert tokens.shape == (2, 2 * 5 * 4, 48)  # 2 views x 5 latent frames x (32/16)^2 tokens: 2.5x the clip's 16
    layout = TokenLayout.from_clip(5, 32, 2, temporal_factor=temporal_factor("per_frame"))
    assert layout.num_tokens == tokens.shape[1] and per_frame.temporal_factor == 1
    view1 = tokenizer.to_unit_range(x[:, :, 1].permute(0, 2, 1, 3, 4))  # [B, 3, T, R, R]
    for t in range(5):  # view-major, then time, then space: view 1's frame t is its own one-frame encoding
        alone = tokenizer.encode(view1[:, :, t : t + 1]).flatten(2).transpose(1, 2)
        torch.testing.assert_close(tokens[:, 20 + 4 * t : 20 + 4 * (t + 1)], alone, atol=1e-5, rtol=1e-5)
    clip_tokens, _ = tokenizer(x)
    torch.testing.assert_close(tokens[:, :4], clip_tokens[:, :4], atol=1e-5, rtol=1e-5)  # causality: frame 0 alike
    torch.testing.assert_close(target[:, 4:], tokens[:, 36:], atol=1e-5, rtol=1e-5)  # view 1's last frame
    assert per_frame.fingerprint() != VideoTokenizer(tokenizer.vae, 5, "last").fingerprint()
    with pytest.raises(ValueError, match="encoding must be one of"):
        TokenizerConfig("compact", encoding="2d")

import torch

from fvla_rl.models.gating import TokenLayout
from fvla_rl.models.reconstruction import QueryPool, ReconstructionConfig, ReconstructionDecoder


def test_query_pool_weights_are_a_softmax_over_visual_tokens():
    pool = QueryPool(16, 5)
    w = pool.attention_weights(torch.randn(2, 9, 16))
    assert w.shape == (2, 5, 9)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 5))


def test_query_pool_of_identical_tokens_returns_that_token():
    pool = QueryPool(16, 3)
    tok = torch.randn(1, 1, 16).expand(2, 7, 16)
    torch.testing.assert_close(pool(tok), tok[:, :3])


def test_decoder_output_matches_first_frame_target_shape():
    lay = TokenLayout.from_clip(17, 64)
    dec = ReconstructionDecoder(
        ReconstructionConfig(heads=2, layers=3), width=16, token_dim=48, num_target_tokens=lay.num_target_tokens
    )
    out = dec(torch.randn(2, lay.num_tokens // 2, 16))
    assert out.shape == (2, lay.num_target_tokens, 48) == (2, 32, 48)

"""The tiny world the analysis commands are tested in: a synthetic store (5 episodes of 40 frames at 32², random pixels,
random-walk actions), a random compact VAE saved as the store's tokenizer with its latent cache (stride 2), a tiny
random teacher and student in the real model format, the (b)/(c)/(d) gating ablations as tiny pretrain models, and a
store without a cache. Built once per session (~5 s beyond the imports)."""

import pytest
import torch

R, LENGTH, EPISODES = 32, 40, 5


def smooth_episode(seed: int):
    """An episode whose actions are a random walk (chunks that differ, but smoothly) and whose frames are random."""
    from tests.conftest import synthetic_episode

    ep = synthetic_episode(LENGTH, resolution=R, seed=seed)
    g = torch.Generator().manual_seed(100 + seed)
    ep.set("action", (0.2 * torch.randn(LENGTH, 7, generator=g)).cumsum(0))
    return ep


@pytest.fixture(scope="session")
def models(tmp_path_factory):
    """(store, teacher dir, student dir, bare store without a cache)."""
    from fvla_rl.data.clips import ClipSampler
    from fvla_rl.data.latents import build_store_cache
    from fvla_rl.data.store import EpisodeStore, StoreMeta
    from fvla_rl.envs.maniskill import PROPRIO_FIELDS
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
    from tests.models.conftest import jvpm, tiny_student

    root = tmp_path_factory.mktemp("analysis")
    stores = []
    for name in ("store", "bare"):
        store = EpisodeStore.create(
            root / name,
            StoreMeta(
                resolution=R,
                control_mode="pd_ee_delta_pose",
                max_frames=EPISODES * LENGTH,
                proprio_fields=PROPRIO_FIELDS,  # as `fvla collect` records them: qpos, qvel, goal_pos
            ),
        )
        for i in range(EPISODES):
            store.append_episode(smooth_episode(i), task="PickCube-v1", instruction="pick up the cube", seed=i)
        stores.append(EpisodeStore.open(root / name))
    store, bare = stores
    torch.manual_seed(0)
    tok = build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))
    tok.vae.save_pretrained(root / "tok")
    tok = build_tokenizer(TokenizerConfig("compact", pretrained_path=str(root / "tok"), clip_frames=5))
    build_store_cache(
        store,
        ClipSampler(store, horizon=5, chunk=4),
        tok,
        stride=2,
        dtype=torch.float32,
        info={"tokenizer_dir": str(root / "tok")},
    )
    jvpm().save_pretrained(
        root / "teacher", extra={"store": str(store.path), "tokenizer_dir": str(root / "tok"), "recon_frame": "first"}
    )
    tiny_student("oft").save_pretrained(root / "student")  # no extra.store: the command needs --store
    return store.path, root / "teacher", root / "student", bare.path


@pytest.fixture(scope="session")
def variants(models, tmp_path_factory):
    """Tiny random pretrain models of the gating ablations (b) motor_only, (c) split_no_gate, (d) full (a flow head, so
    that its sampling noise is exercised), saved as pretraining saves them: store, tokenizer and normaliser recorded."""
    from fvla_rl.data.stats import store_statistics
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.normalizer import Normalizer, normalizer_extra
    from tests.models.conftest import jvpm

    store, teacher, _, _ = models
    root = tmp_path_factory.mktemp("variants")
    extra = {
        "store": str(store),
        "tokenizer_dir": str(teacher.parent / "tok"),
        "recon_frame": "first",
        **normalizer_extra(Normalizer.from_stats(**store_statistics(EpisodeStore.open(store), "quantile"))),
    }
    dirs = {}
    for ablation, head in (("motor_only", "oft"), ("split_no_gate", "oft"), ("full", "flow")):
        dirs[ablation] = root / ablation / "model"
        jvpm(ablation, head=head).save_pretrained(dirs[ablation], extra=extra)
    return dirs

"""The teacher-embedding cache: M_f of every latent-cache window, keyed by the teacher and the latent cache, never
stale, complete or absent after a crash, and a clear error when damaged."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler
from fvla_rl.data.latents import CacheError, CachedClipSampler, build_store_cache
from fvla_rl.data.teacher_cache import TeacherCache, build_teacher_cache, open_teacher_cache
from fvla_rl.models.gating import GatedEncoderConfig, JointVisuomotorEncoder, TokenLayout
from fvla_rl.models.teacher import Teacher
from tests.data.test_latents import pixel_sampler, store, tokenizer  # noqa: F401  (fixtures)

torch.set_num_threads(1)

LAYOUT = TokenLayout(views=2, latent_frames=2, spatial_h=1, spatial_w=1)  # the 16x16, 5-frame store: 4 tokens


def make_teacher(seed=0, target_tokens=2) -> Teacher:
    torch.manual_seed(seed)
    enc = GatedEncoderConfig(width=16, heads=2, mlp_ratio=2.0, encoder_layers=1, visual_layers=1, motor_iterations=1)
    return Teacher(JointVisuomotorEncoder(enc, LAYOUT, 48), target_tokens=target_tokens)


@pytest.fixture
def latents(store, tokenizer):  # noqa: F811
    return build_store_cache(store, pixel_sampler(store), tokenizer, stride=2, dtype=torch.float16)[0]


def test_cache_holds_the_teachers_embedding_of_every_latent_window(latents):
    teacher = make_teacher()
    cache, built = build_teacher_cache(teacher, latents, torch.float32, batch_size=3)
    assert built and cache.path.parent == latents.root.parent / "teacher_cache"
    ids = latents.ids()
    assert torch.equal(cache.ids(), ids) and cache.info["stride"] == 2
    want = teacher(latents.get(ids)[keys.CLIP_TOKENS])
    assert want.shape == (7, 2, 16)
    torch.testing.assert_close(
        cache.get(ids)[keys.TEACHER_EMBEDDING], want, atol=1e-6, rtol=1e-6
    )  # float32: batching only
    again, built = build_teacher_cache(teacher, latents, torch.float32)
    assert not built and again.path == cache.path
    half, built = build_teacher_cache(teacher, latents, torch.float16)  # another dtype: rebuilt
    assert built and half.meta["dtype"] == "float16"
    # float16 storage: 11 significant bits, so |error| <= 2^-11 of the value (plus a floor near zero)
    torch.testing.assert_close(half.get(ids)[keys.TEACHER_EMBEDDING], want, atol=1e-3, rtol=2**-11)


def test_fingerprint_changes_with_the_weights_the_target_tokens_and_the_latent_cache(
    store, tokenizer, latents, tmp_path
):  # noqa: F811
    fp = open_teacher_cache(make_teacher(), latents).fingerprint
    assert open_teacher_cache(make_teacher(), latents).fingerprint == fp  # same weights, same key
    assert open_teacher_cache(make_teacher(seed=1), latents).fingerprint != fp  # retrained teacher
    assert open_teacher_cache(make_teacher(target_tokens=4), latents).fingerprint != fp
    finer, _ = build_store_cache(store, pixel_sampler(store), tokenizer, stride=1, dtype=torch.float16)
    assert finer.fingerprint == latents.fingerprint  # the same latent cache directory, rebuilt with more windows
    assert open_teacher_cache(make_teacher(), finer).fingerprint != fp


def test_a_model_directorys_teacher_is_keyed_by_its_weights_file(tmp_path):
    from tests.models.conftest import jvpm

    model = jvpm()
    model.save_pretrained(tmp_path / "m")
    first = Teacher.from_pretrained(tmp_path / "m", target_tokens=4).fingerprint()
    assert Teacher.from_pretrained(tmp_path / "m", target_tokens=4).fingerprint() == first
    with torch.no_grad():
        model.encoder.proj.weight.add_(1e-3)  # "retrained": another weights file
    model.save_pretrained(tmp_path / "m")
    assert Teacher.from_pretrained(tmp_path / "m", target_tokens=4).fingerprint() != first


def test_a_stale_cache_is_never_reused(store, tokenizer, latents):  # noqa: F811
    old, _ = build_teacher_cache(make_teacher(), latents, torch.float32)
    new, built = build_teacher_cache(make_teacher(seed=1), latents, torch.float32)
    assert built and new.path != old.path
    assert not torch.allclose(
        new.get(latents.ids())[keys.TEACHER_EMBEDDING], old.get(latents.ids())[keys.TEACHER_EMBEDDING]
    )
    finer, _ = build_store_cache(store, pixel_sampler(store), tokenizer, stride=1, dtype=torch.float16)
    rebuilt, built = build_teacher_cache(make_teacher(), finer, torch.float32)
    assert built and rebuilt.path != old.path and len(rebuilt) == 12 and len(old) == 7


@pytest.mark.parametrize(
    "damage, why",
    [
        (
            lambda c: (c.path / "shard-00000.pt").write_bytes((c.path / "shard-00000.pt").read_bytes()[:100]),
            "shard-00000.pt has 100 bytes",
        ),
        (lambda c: (c.path / "ids.pt").unlink(), "ids.pt is missing"),
        (lambda c: (c.path / "meta.json").write_text("{not json"), "meta.json unreadable"),
    ],
)
def test_a_damaged_cache_is_a_clear_error_and_the_builder_rebuilds_it(latents, damage, why):
    teacher = make_teacher()
    cache, _ = build_teacher_cache(teacher, latents, torch.float32)
    damage(cache)
    reader = TeacherCache(cache.root, cache.fingerprint, torch.float32)
    with pytest.raises(
        CacheError, match=rf"teacher-embedding cache .* is damaged \({why}.*\): delete it \(`rm -r {reader.path}`\)"
    ):
        reader.get(latents.ids()[:2])
    rebuilt, built = build_teacher_cache(teacher, latents, torch.float32)
    assert built and len(TeacherCache(cache.root, cache.fingerprint, torch.float32)) == 7


def test_a_shard_of_other_shapes_is_a_clear_error(latents):
    cache, _ = build_teacher_cache(make_teacher(), latents, torch.float32)
    meta = json.loads((cache.path / "meta.json").read_text())
    meta["shapes"][keys.TEACHER_EMBEDDING] = [3, 16]  # meta.json promises another shape than the shard holds
    (cache.path / "meta.json").write_text(json.dumps(meta))
    reader = TeacherCache(cache.root, cache.fingerprint, torch.float32)
    with pytest.raises(
        CacheError, match=r"shard-00000.pt: teacher_embedding is \[7, 2, 16\], meta.json records \[7, 3, 16\]"
    ):
        reader.get(latents.ids()[:1])


def test_a_build_that_dies_midway_leaves_no_cache_and_a_rerun_builds_it_whole(latents):
    teacher, calls = make_teacher(), []

    class Dies:
        fingerprint = teacher.fingerprint

        def __call__(self, tokens):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt  # a kill between two batches
            return teacher(tokens)

    with pytest.raises(KeyboardInterrupt):
        build_teacher_cache(Dies(), latents, torch.float32, batch_size=2)
    cache = open_teacher_cache(teacher, latents, torch.float32)
    assert not cache.exists and cache.path.with_name(cache.path.name + ".partial").exists()
    cache, built = build_teacher_cache(teacher, latents, torch.float32, batch_size=2)
    assert built and len(cache) == 7 and not cache.path.with_name(cache.path.name + ".partial").exists()


def test_a_sampler_over_the_teacher_cache_draws_the_windows_of_the_latent_one(store, latents):  # noqa: F811
    teacher = make_teacher()
    cache, _ = build_teacher_cache(teacher, latents, torch.float32)

    def sampler(c):
        return CachedClipSampler(
            ClipSampler(
                store, batch_size=16, horizon=5, chunk=4, pixels=False, generator=torch.Generator().manual_seed(3)
            ),
            c,
            store,
        )

    with_tokens, with_m_f = sampler(latents).sample(), sampler(cache).sample()
    assert keys.CLIP_TOKENS not in with_m_f.keys() and torch.equal(with_tokens[keys.STEP], with_m_f[keys.STEP])
    torch.testing.assert_close(
        with_m_f[keys.TEACHER_EMBEDDING], teacher(with_tokens[keys.CLIP_TOKENS]), atol=1e-6, rtol=1e-6
    )

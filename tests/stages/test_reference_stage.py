"""The `reference` stage through its real entry point on the pretrain tests' small store: it trains with the
students' loop, resumes exactly (its augmentation included), saves a policy directory that FutureVLAPolicy loads,
and draws the same windows as the students."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.envs.maniskill import PROPRIO_DIM
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.stages.reference import ReferenceStageConfig, reference
from tests.stages.test_pretrain_stage import store  # noqa: F401  (the fixture)


def cfg(store, run_root, **kw):
    base = dict(
        store=str(store),
        run_root=str(run_root),
        steps=12,
        batch_size=4,
        warmup_steps=1,
        val_every=4,
        val_batches=1,
        checkpoint_every=4,
        log_every=2,
        logger="none",
        progress=False,
        channels=[8, 16],
        view_features=16,
        width=32,
        layers=1,
        window_stride=2,
        lr=3e-3,
    )
    return ReferenceStageConfig(**{**base, **kw})


def rows(run_dir):
    return [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_the_reference_trains_and_saves_a_policy_that_acts_in_env_units(store, tmp_path):  # noqa: F811
    res = reference(cfg(store, tmp_path, steps=30))
    r = rows(res.run_dir)
    assert r[-1]["train/loss_action"] < r[0]["train/loss_action"] and "val/loss_action" in r[-1]
    policy = FutureVLAPolicy.from_pretrained(res.model_dir, execute_steps=2)
    td = policy(obs := _observation())
    assert td["vla_action", "chunk"].shape == (2, 2, 7) and policy.use_state
    with pytest.raises(KeyError, match="proprio"):
        policy(obs.exclude(keys.PROPRIO))


def test_a_resumed_reference_repeats_the_uninterrupted_runs_losses(store, tmp_path, monkeypatch):  # noqa: F811
    from fvla_rl.runs import train

    straight = reference(cfg(store, tmp_path / "a", steps=8))
    real = train.train_step

    def dies_at_step_6(*args, **kw):  # an interrupted run: the step-4 checkpoint is its last
        if args[6] == 6:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(train, "train_step", dies_at_step_6)
    with pytest.raises(KeyboardInterrupt):
        reference(cfg(store, tmp_path / "b", steps=8))
    monkeypatch.setattr(train, "train_step", real)
    resumed = reference(cfg(store, tmp_path / "b", steps=8))
    strip = lambda rs: [{k: v for k, v in x.items() if not k.startswith("time/")} for x in rs]  # noqa: E731
    assert strip(rows(resumed.run_dir)) == strip(rows(straight.run_dir))  # the shift generator is restored too


def test_the_w_and_wo_jvpm_students_and_the_reference_draw_the_same_windows(store):  # noqa: F811
    """Windows from the latent cache (w/ JVPM) and from the store alone (wo/ JVPM, reference) are the same windows for
    one stride and seed: the starts lie on the cache's grid, so no snapping moves them."""
    from fvla_rl.data.latents import make_clip_source
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer

    s = EpisodeStore.open(store)
    tok = build_tokenizer(
        TokenizerConfig(preset="compact", pretrained_path=str(store / "tokenizer" / "compact"), clip_frames=5)
    )
    draws = []
    for tokens in ("cache", "none"):
        src = make_clip_source(
            s, tok, None, 8, 5, None, tokens, torch.Generator().manual_seed(3), pixels=True, stride=2
        )
        draws.append(
            [
                (b[keys.EPISODE].tolist(), b[keys.STEP].tolist(), b[keys.PIXELS])
                for b in (src.sample() for _ in range(3))
            ]
        )
    for (ea, sa, pa), (eb, sb, pb) in zip(*draws):
        assert ea == eb and sa == sb and all(x % 2 == 0 for x in sa) and torch.equal(pa, pb)


def _observation(b=2):
    from tests.models.conftest import current_pixels

    from tensordict import TensorDict

    td = TensorDict(
        {keys.PIXELS: current_pixels(b)[..., :32, :32].contiguous(), keys.PROPRIO: torch.randn(b, PROPRIO_DIM)},
        batch_size=[b],
    )
    td[keys.INSTRUCTION] = ["push the cube"] * b
    return td


@pytest.mark.slow
def test_the_reference_acts_through_fvla_evaluate(store, tmp_path):  # noqa: F811
    from fvla_rl.stages.evaluate import EvaluateConfig, evaluate

    model = reference(cfg(store, tmp_path, steps=4)).model_dir
    res = evaluate(
        EvaluateConfig(
            policy=str(model),
            store=None,
            tasks=["PushCube"],
            resolution=32,
            episodes_per_task=1,
            execute_steps=4,
            max_steps=12,
            workers=0,
            videos_per_task=0,
            run_root=str(tmp_path),
            progress=False,
        )
    )
    assert res["tasks"]["PushCube-v1"]["runs"][0]["length"] == 12 and res["max_steps"] == {"PushCube-v1": 12}


def test_a_moving_average_leaves_training_alone_is_saved_as_the_model_and_resumes_exactly(
    store,
    tmp_path,
    monkeypatch,  # noqa: F811
):
    from safetensors.torch import load_file

    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.runs import train

    def weights(model_dir):
        return load_file(model_dir / read_config(model_dir)["weights"])

    plain = reference(cfg(store, tmp_path / "plain", steps=8))
    averaged = reference(cfg(store, tmp_path / "ema", steps=8, ema_decay=0.9))
    raw, avg, ref = (weights(d) for d in (averaged.run_dir / "model_raw", averaged.model_dir, plain.model_dir))
    assert raw.keys() == ref.keys() and all(torch.equal(raw[k], ref[k]) for k in ref)  # the average is a bystander
    assert any(not torch.equal(avg[k], raw[k]) for k in raw)
    last = rows(averaged.run_dir)[-1]
    assert "val_ema/loss_action" in last and last["val/loss_action"] == rows(plain.run_dir)[-1]["val/loss_action"]
    FutureVLAPolicy.from_pretrained(averaged.model_dir, execute_steps=2)  # a policy directory like any other

    real = train.train_step

    def dies_at_step_6(*args, **kw):  # the step-4 checkpoint, with its average, is the last
        if args[6] == 6:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(train, "train_step", dies_at_step_6)
    with pytest.raises(KeyboardInterrupt):
        reference(cfg(store, tmp_path / "cut", steps=8, ema_decay=0.9))
    monkeypatch.setattr(train, "train_step", real)
    resumed = reference(cfg(store, tmp_path / "cut", steps=8, ema_decay=0.9))
    again = weights(resumed.model_dir)
    assert all(torch.equal(again[k], avg[k]) for k in avg)
    strip = lambda rs: [{k: v for k, v in x.items() if not k.startswith("time/")} for x in rs]  # noqa: E731
    assert strip(rows(resumed.run_dir)) == strip(rows(averaged.run_dir))

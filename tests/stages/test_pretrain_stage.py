"""The `pretrain` stage through its real entry point on the tokenizer stage's small structured store
(32x32, 5-frame clips, a fitted compact VAE and its latent cache): it trains, validates on held-out
episodes, checkpoints, resumes exactly after SIGKILL, stops on a NaN and writes the teacher's model."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from fvla_rl.data.store import EpisodeStore
from fvla_rl.models.jvpm import JVPModel
from fvla_rl.models.teacher import Teacher
from fvla_rl.runs import NonFiniteLossError
from fvla_rl.stages.pretrain import PretrainConfig, pretrain
from fvla_rl.stages.tokenizer import tokenizer_stage
from tests.stages.test_tokenizer_stage import make_store, tiny


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("pre") / "store"
    make_store(path)
    tokenizer_stage(tiny(path, steps=10))
    return path


def cfg(store, run_root, **kw):
    base = dict(
        store=str(store),
        run_root=str(run_root),
        horizon=5,
        steps=12,
        batch_size=4,
        warmup_steps=2,
        val_every=4,
        val_batches=1,
        checkpoint_every=4,
        log_every=2,
        logger="none",
        progress=False,
        threads=1,
    )
    return PretrainConfig(**{**base, **kw})


def losses(run_dir):
    return [(r["step"], r["train/loss"]) for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())]


def test_pretrain_trains_validates_and_writes_the_teachers_model(store, tmp_path):
    res = pretrain(cfg(store, tmp_path, steps=30, lr=3e-3))
    rows = [json.loads(l) for l in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["train/loss"] < rows[0]["train/loss"]
    assert {"val/loss_action", "val/loss_recon", "train/gate_0", "train/grad_norm", "time/samples_per_s"} <= set(
        rows[-1]
    )
    split = json.loads((res.run_dir / "split.json").read_text())
    assert split["held_out_episodes"] and not set(split["held_out_episodes"]) & set(split["train_episodes"])
    assert (res.run_dir / "plots" / "train.png").exists() and (res.run_dir / "normalizer.json").exists()
    teacher = Teacher.from_pretrained(res.model_dir)
    assert not any(p.requires_grad for p in teacher.parameters())
    assert JVPModel.from_pretrained(res.model_dir).layout.num_tokens == 16


@pytest.mark.slow  # two training subprocesses and a SIGKILL (~30 s)
def test_a_run_killed_mid_training_resumes_with_the_same_losses(store, tmp_path):
    straight = pretrain(cfg(store, tmp_path / "a"))
    want = losses(straight.run_dir)
    args = [
        sys.executable,
        "-m",
        "fvla_rl.stages.pretrain",
        f"store={store}",
        f"run_root={tmp_path / 'b'}",
        "horizon=5",
        "steps=12",
        "batch_size=4",
        "warmup_steps=2",
        "val_every=4",
        "val_batches=1",
        "checkpoint_every=4",
        "log_every=2",
        "logger=none",
        "progress=false",
        "threads=1",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir = tmp_path / "b" / "pretrain" / "default"
    deadline = time.time() + 300
    while time.time() < deadline and not (run_dir / "checkpoints" / "latest.json").exists():
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # somewhere after the first checkpoint
    proc.wait()
    assert (run_dir / "checkpoints" / "latest.json").exists()
    killed_at = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["step"]
    out = subprocess.run(args, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert killed_at < 12 and f"resuming {run_dir} from step {killed_at}" in out.stdout
    assert losses(run_dir) == want


def test_a_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(store, tmp_path, monkeypatch):
    import fvla_rl.objectives.pretrain as obj

    real = obj.PretrainLoss.forward
    calls = {"n": 0}

    def poisoned(self, td):
        out = real(self, td)
        calls["n"] += 1
        if self.training and calls["n"] == 7:
            out["loss_action"] = out["loss_action"] * float("nan")
        return out

    monkeypatch.setattr(obj.PretrainLoss, "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match="last good checkpoint \\(step 4\\)"):
        pretrain(cfg(store, tmp_path, val_every=100))
    ckpts = json.loads((tmp_path / "pretrain" / "default" / "checkpoints" / "latest.json").read_text())
    assert ckpts["step"] == 4


def test_a_store_without_a_latent_cache_says_how_to_build_it(tmp_path):
    make_store(tmp_path / "bare")
    with pytest.raises(FileNotFoundError, match="fvla tokenizer store="):
        pretrain(cfg(tmp_path / "bare", tmp_path))


# --- a mixture of two stores: the structured ManiSkill-like store and an imported LeRobot dataset


@pytest.fixture(scope="module")
def lerobot_store(store, tmp_path_factory):
    """The LeRobot v2.1 fixture imported at the store's 32x32 (two views, 7-D actions, 8-D state where the
    ManiSkill-like store has 21-D proprio), cached with the first store's tokenizer (no fit of its own:
    one model reads one token space)."""
    from fvla_rl.data.lerobot import import_lerobot
    from tests.data.lerobot_fixtures import write_v21

    root = tmp_path_factory.mktemp("lr")
    write_v21(root / "dataset", lengths=(12, 15, 10, 13))
    path = root / "lerobot"
    import_lerobot(root / "dataset", path, resolution=32, progress=False)
    tokenizer_stage(tiny(path, preset="wan2.2", pretrained_path=str(store / "tokenizer" / "compact")))
    return path


def mixed(store, lerobot_store, run_root, **kw):
    return cfg(
        store, run_root, stores=[{"path": str(store), "weight": 0.7}, {"path": str(lerobot_store), "weight": 0.3}], **kw
    )


def test_pretrain_on_two_stores_mixes_them_by_weight_and_keeps_each_stores_statistics(store, lerobot_store, tmp_path):
    res = pretrain(mixed(store, lerobot_store, tmp_path, steps=30, log_every=1))
    rows = [json.loads(l) for l in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    frac = sum(r["train/mix_store"] for r in rows) / len(rows)  # equal windows (4 samples): the overall fraction
    assert all(r["train/mix_store"] + r["train/mix_lerobot"] == pytest.approx(1.0) for r in rows)
    assert abs(frac - 0.7) < 4 * (0.21 / 120) ** 0.5, frac  # 120 samples, 4 sigma
    assert rows[-1]["train/loss"] < rows[0]["train/loss"] and "val/loss_action" in rows[-1]
    stats = json.loads((res.run_dir / "normalizer.json").read_text())["stores"]
    assert [s["name"] for s in stats] == ["store", "lerobot"] and stats[0]["tasks"] == ["PickCube-v1"]
    assert (
        stats[1]["tasks"] == EpisodeStore.open(lerobot_store).meta.tasks
        and stats[1]["tasks"][0] == "pick_up_the_red_cube"
    )
    lows = [s["normalizer"]["metadata"]["action_low"] for s in stats]
    assert lows[0] != lows[1]  # the synthetic store's actions count 1..14, LeRobot's are uniform in [-1, 1]
    split = json.loads((res.run_dir / "split.json").read_text())["stores"]
    assert [len(s["held_out_episodes"]) for s in split] == [1, 1]
    extra = json.loads((res.model_dir / "config.json").read_text())["extra"]
    assert "store_normalizers" in extra and "normalizer" not in extra and len(extra["stores"]) == 2


def test_a_mixture_interrupted_after_a_checkpoint_resumes_with_the_same_losses(
    store, lerobot_store, tmp_path, monkeypatch, capsys
):
    import gc

    import fvla_rl.runs.train as train_mod

    want = losses(pretrain(mixed(store, lerobot_store, tmp_path / "a")).run_dir)
    real = train_mod.train_step

    def killed_at_9(*args, **kw):
        if args[6] == 9:  # the step
            raise RuntimeError("killed")  # as a SIGKILL would, after the step-8 checkpoint
        return real(*args, **kw)

    monkeypatch.setattr(train_mod, "train_step", killed_at_9)
    with pytest.raises(RuntimeError, match="killed"):
        pretrain(mixed(store, lerobot_store, tmp_path / "b"))
    gc.collect()  # the interrupted run's directory lock goes with its frames
    monkeypatch.setattr(train_mod, "train_step", real)
    res = pretrain(mixed(store, lerobot_store, tmp_path / "b"))
    assert f"resuming {res.run_dir} from step 8" in capsys.readouterr().out
    assert losses(res.run_dir) == want


def test_a_second_store_without_a_cache_of_the_first_stores_tokenizer_gets_the_command(store, tmp_path):
    make_store(tmp_path / "bare")
    with pytest.raises(
        FileNotFoundError, match=f"fvla tokenizer store={tmp_path / 'bare'} preset=wan2.2 pretrained_path="
    ):
        pretrain(cfg(store, tmp_path, stores=[{"path": str(store)}, {"path": str(tmp_path / "bare")}]))

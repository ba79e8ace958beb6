import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.models import graphs
from fvla_rl.models.jvpm import JVPModel
from fvla_rl.objectives import PretrainLoss
from fvla_rl.runs import NonFiniteLossError, RunDir, RunError, check_finite, load_checkpoint, save_checkpoint
from tests.models.conftest import batch, jvpm


def make_training(seed):
    torch.manual_seed(seed)
    model = jvpm(head="flow")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 3))
    return model, opt, sched, torch.Generator().manual_seed(seed)


def train(model, opt, sched, gen, steps):
    loss_fn = PretrainLoss(graphs.make_pretrain_representation(model.encoder, model.decoder), model.head)
    losses = []
    for _ in range(steps):
        td = batch()
        td[keys.CLIP_TOKENS] = torch.randn(td[keys.CLIP_TOKENS].shape, generator=gen)  # the "sampler"
        out = loss_fn(td)  # the flow head draws noise and tau from the global RNG
        total = out["loss_action"] + out["loss_recon"]
        opt.zero_grad()
        total.backward()
        opt.step()
        sched.step()
        losses.append(total.item())
    return losses


def test_resume_from_a_checkpoint_repeats_the_uninterrupted_losses_exactly(tmp_path):
    straight = train(*make_training(0), steps=6)
    model, opt, sched, gen = make_training(0)
    first = train(model, opt, sched, gen, steps=3)
    save_checkpoint(tmp_path, 3, {"model": model}, opt, sched, {"sampler": gen})
    train(model, opt, sched, gen, steps=2)  # the process goes on a little, then dies: lost work

    ckpt = load_checkpoint(tmp_path)
    model2, opt2, sched2, gen2 = make_training(123)  # a fresh process builds everything anew
    from fvla_rl.models.checkpoint import load_weights

    load_weights(model2, ckpt.model_dir("model"))
    ckpt.restore(opt2, sched2, {"sampler": gen2})
    assert ckpt.step == 3
    assert first + train(model2, opt2, sched2, gen2, steps=3) == straight


def test_a_crash_while_writing_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch):
    model, opt, sched, gen = make_training(0)
    save_checkpoint(tmp_path, 1, {"model": model}, opt, sched)
    monkeypatch.setattr(torch, "save", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, 2, {"model": model}, opt, sched)
    monkeypatch.undo()
    assert load_checkpoint(tmp_path).step == 1
    JVPModel.from_pretrained(load_checkpoint(tmp_path).model_dir("model"))
    save_checkpoint(tmp_path, 2, {"model": model}, opt, sched)  # the next writer clears the partial one
    assert not list(tmp_path.glob("*.partial")) and load_checkpoint(tmp_path).step == 2


def truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def two_checkpoints(tmp_path):
    """Checkpoints at steps 3 and 5 of one run, and the losses of steps 4..6 of the uninterrupted run."""
    straight = train(*make_training(0), steps=6)
    model, opt, sched, gen = make_training(0)
    train(model, opt, sched, gen, steps=3)
    save_checkpoint(tmp_path, 3, {"model": model}, opt, sched, {"sampler": gen})
    train(model, opt, sched, gen, steps=2)
    save_checkpoint(tmp_path, 5, {"model": model}, opt, sched, {"sampler": gen})
    return straight[3:]


def resumed_losses(ckpt, steps):
    from fvla_rl.models.checkpoint import load_weights

    model, opt, sched, gen = make_training(123)
    load_weights(model, ckpt.model_dir("model"))
    ckpt.restore(opt, sched, {"sampler": gen})
    return train(model, opt, sched, gen, steps=steps)


@pytest.mark.parametrize("damaged", ["state.pt", "model/*.safetensors", "model/config.json"])
def test_a_damaged_latest_checkpoint_falls_back_to_the_previous_one_with_a_warning(tmp_path, caplog, damaged):
    after_3 = two_checkpoints(tmp_path)
    (bad,) = (tmp_path / "step-00000005").glob(damaged)
    truncate(bad)
    with caplog.at_level("WARNING", logger="fvla_rl.runs.checkpoint"):
        ckpt = load_checkpoint(tmp_path)
    assert ckpt.step == 3 and ckpt.path == tmp_path / "step-00000003"
    (warning,) = [r.getMessage() for r in caplog.records]
    assert str(bad) in warning and "previous good checkpoint" in warning and "step 3" in warning and "\n" not in warning
    assert resumed_losses(ckpt, 3) == after_3  # the fallback resumes exactly


def test_the_next_checkpoint_after_a_fallback_replaces_the_damaged_one(tmp_path):
    two_checkpoints(tmp_path)
    truncate(tmp_path / "step-00000005" / "state.pt")
    model, opt, sched, _ = make_training(0)
    save_checkpoint(tmp_path, 4, {"model": model}, opt, sched)  # the resumed run, one step on from 3
    assert sorted(p.name for p in tmp_path.glob("step-*")) == ["step-00000003", "step-00000004"]
    assert load_checkpoint(tmp_path).step == 4


def test_a_latest_checkpoint_that_was_deleted_falls_back_too(tmp_path):
    import shutil

    two_checkpoints(tmp_path)
    shutil.rmtree(tmp_path / "step-00000005")
    assert load_checkpoint(tmp_path).step == 3


def test_no_good_checkpoint_is_an_error_naming_the_damaged_path_and_what_to_do(tmp_path):
    ckpts = tmp_path / "run" / "checkpoints"
    model, opt, sched, _ = make_training(0)
    save_checkpoint(ckpts, 3, {"model": model}, opt, sched)
    save_checkpoint(ckpts, 5, {"model": model}, opt, sched)
    truncate(next((ckpts / "step-00000005" / "model").glob("*.safetensors")))
    truncate(ckpts / "step-00000003" / "state.pt", keep=0)
    with pytest.raises(RunError) as err:
        load_checkpoint(ckpts)
    msg = str(err.value)
    assert str(ckpts / "step-00000005" / "model") in msg and str(ckpts / "step-00000003" / "state.pt") in msg
    assert f"Delete {tmp_path / 'run'} to start this run over" in msg and "name=<new name>" in msg and "\n" not in msg


def test_only_the_last_checkpoints_are_kept(tmp_path):
    model, opt, sched, _ = make_training(0)
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, {"model": model}, opt, sched, keep=2)
    assert sorted(p.name for p in tmp_path.glob("step-*")) == ["step-00000002", "step-00000003"]


def test_non_finite_loss_names_the_step_and_the_kept_checkpoint():
    check_finite({"loss_action": torch.tensor(0.3)}, step=5)
    with pytest.raises(NonFiniteLossError, match="step 7.*last good checkpoint \\(step 5\\)"):
        check_finite({"loss_action": torch.tensor(float("nan")), "loss_recon": 1.0}, step=7, last_checkpoint=5)


def test_a_run_directory_has_one_writer_and_refuses_another_config(tmp_path):
    run = RunDir(tmp_path / "run", {"lr": 1e-3, "steps": 10})
    with pytest.raises(RunError, match="being written by pid"):
        RunDir(tmp_path / "run", {"lr": 1e-3, "steps": 10})
    run.close()
    with pytest.raises(
        RunError, match=r"another config \(lr 0.001 -> 0.01\): .*old values \(lr=0.001\).*name=<new name>"
    ) as refused:
        RunDir(tmp_path / "run", {"lr": 1e-2, "steps": 10})
    with pytest.raises(
        RunError, match="another config"
    ):  # not "being written": the refusal (still referenced) let go of the lock
        RunDir(tmp_path / "run", {"lr": 1e-2, "steps": 10})
    assert refused.tb is not None
    again = RunDir(tmp_path / "run", {"lr": 1e-3, "steps": 20})  # more steps: a continuation
    assert again.resumed and json.loads((tmp_path / "run" / "config.json").read_text())["steps"] == 20
    assert "commit" in json.loads((tmp_path / "run" / "git.json").read_text())
    machine = json.loads((tmp_path / "run" / "machine.json").read_text())
    assert machine["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert machine["torch"] == torch.__version__
    again.close()


def test_a_run_started_by_older_code_resumes_when_new_fields_are_at_their_defaults(tmp_path):
    RunDir(tmp_path / "run", {"lr": 1e-3}).close()  # older code: no grad_accum field yet
    defaults = {"lr": 3e-4, "grad_accum": 1}
    RunDir(tmp_path / "run", {"lr": 1e-3, "grad_accum": 1}, defaults=defaults).close()  # the default: the same run
    with pytest.raises(RunError, match=r"grad_accum \(not set\) -> 4\).*old values \(grad_accum=1\)"):
        RunDir(tmp_path / "run", {"lr": 1e-3, "grad_accum": 4}, defaults=defaults)  # a new setting: another run


def test_metrics_are_truncated_to_the_checkpoint_on_resume(tmp_path):
    with RunDir(tmp_path, {}) as run:
        for s in range(1, 6):
            run.log({"train/loss": float(s)}, s)
        run.truncate_metrics(3)
        assert [r["step"] for r in run.read_metrics()] == [1, 2, 3]
        run.log({"train/loss": 9.0}, 4)
        assert [r["step"] for r in run.read_metrics()] == [1, 2, 3, 4]


def test_plots_are_written_per_metric_prefix(tmp_path):
    from fvla_rl.runs.plots import plot_metrics

    rows = [{"step": s, "train/loss_action": 1 / s, "train/lr": 1e-3, "eval/success": 0.5} for s in range(1, 5)]
    paths = plot_metrics(rows, tmp_path)
    assert sorted(p.name for p in paths) == ["eval.png", "train.png"] and all(p.stat().st_size > 1000 for p in paths)

"""User errors of training through the real `fvla` entry point (`fvla_rl.cli.main`): each ends in one `error:` line
with exit status 2 and no traceback, names the path, and the command it suggests works. A tiny pretrain run on the
tokenizer stage's small store (as tests/stages/test_pretrain_stage.py) is the training run."""

import json
import re
import shlex

import pytest

from fvla_rl.cli import main
from fvla_rl.runs import load_checkpoint
from fvla_rl.stages.tokenizer import tokenizer_stage
from tests.stages.test_tokenizer_stage import make_store, tiny


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "store"
    make_store(path)
    tokenizer_stage(tiny(path, steps=1, threads=1))  # the tokens' quality does not matter here
    return path


def pretrain(store, tmp_path, **kw) -> list[str]:
    """``fvla pretrain ...`` of a 8-step run with checkpoints at steps 4 and 8 under ``tmp_path/runs``."""
    base = dict(
        store=store,
        run_root=tmp_path / "runs",
        horizon=5,
        steps=8,
        batch_size=4,
        warmup_steps=2,
        val_every=100,
        val_batches=1,
        checkpoint_every=4,
        log_every=2,
        logger="none",
        progress="false",
        threads=1,
    )
    return ["pretrain", *(f"{k}={v}" for k, v in {**base, **kw}.items()), f"hydra.run.dir={tmp_path / 'hydra'}"]


def fvla(argv, capsys) -> tuple[int, str, str]:
    """Exit status, stdout and stderr of ``fvla argv``."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(code, err) -> str:
    lines = err.strip().splitlines()
    assert code == 2 and "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    return lines[0]


def test_a_non_finite_loss_is_one_line_whose_command_starts_a_new_run(store, tmp_path, capsys, monkeypatch):
    import fvla_rl.objectives.pretrain as obj

    real, calls = obj.PretrainLoss.forward, {"n": 0}

    def poisoned(self, td):
        out = real(self, td)
        calls["n"] += 1
        if self.training and calls["n"] == 6:
            out["loss_action"] = out["loss_action"] * float("nan")
        return out

    monkeypatch.setattr(obj.PretrainLoss, "forward", poisoned)
    line = one_error_line(*fvla(pretrain(store, tmp_path), capsys)[::2])
    run = tmp_path / "runs" / "pretrain" / "default"
    assert (
        line.startswith(f"error: {run}: non-finite loss at step 6") and "last good checkpoint (step 4) is kept" in line
    )
    command = re.search(r"in a new run: (fvla pretrain .*?) \(or check the data", line).group(1)
    argv = shlex.split(command)  # the command typed, at a tenth of the learning rate, in a run of its own
    assert argv == ["fvla"] + [str(a) for a in pretrain(store, tmp_path)] + ["lr=3e-05", "name=default-lr3e-05"]

    monkeypatch.undo()  # the lower learning rate "fixes" it: the suggested command starts and finishes a new run
    code, out, err = fvla(argv[1:], capsys)
    assert code == 0, err
    new = tmp_path / "runs" / "pretrain" / "default-lr3e-05"
    assert json.loads((new / "config.json").read_text())["lr"] == 3e-05 and (new / "model" / "config.json").exists()
    assert (
        json.loads((run / "config.json").read_text())["lr"] == 3e-4 and load_checkpoint(run / "checkpoints").step == 4
    )


def test_a_config_change_in_an_existing_run_is_one_line_naming_the_keys_and_the_old_values_resume_it(
    store, tmp_path, capsys
):
    assert fvla(pretrain(store, tmp_path, steps=4), capsys)[0] == 0
    line = one_error_line(*fvla(pretrain(store, tmp_path, steps=8, lr=1e-3, head="oft"), capsys)[::2])
    run = tmp_path / "runs" / "pretrain" / "default"
    assert f"{run} was started with another config (head 'flow' -> 'oft', lr 0.0003 -> 0.001)" in line
    assert "name=<new name>" in line
    old_values = shlex.split(re.search(r"rerun with the old values \((.*?)\);", line).group(1))
    assert old_values == ["head=flow", "lr=0.0003"]
    code, out, err = fvla(pretrain(store, tmp_path, steps=8, lr=1e-3, head="oft") + old_values, capsys)  # later wins
    assert code == 0, err
    assert f"resuming {run} from step 4" in out and load_checkpoint(run / "checkpoints").step == 8


def test_a_truncated_latest_checkpoint_resumes_from_the_previous_one_and_none_left_is_one_line(store, tmp_path, capsys):
    args = pretrain(store, tmp_path)
    assert fvla(args, capsys)[0] == 0
    run = tmp_path / "runs" / "pretrain" / "default"
    ckpts = run / "checkpoints"
    (weights,) = (ckpts / "step-00000008" / "model").glob("*.safetensors")
    weights.write_bytes(weights.read_bytes()[:1000])
    code, out, err = fvla(args, capsys)
    assert code == 0, err
    (warning,) = [line for line in out.splitlines() if "WARNING" in line]  # Hydra's console log handler: stdout
    assert f"checkpoint {ckpts / 'step-00000008'} is damaged: {weights} does not open" in warning
    assert f"using the previous good checkpoint {ckpts / 'step-00000004'} (step 4)" in warning
    assert f"resuming {run} from step 4" in out and load_checkpoint(ckpts).step == 8  # step 8 written again, whole

    for state in ckpts.glob("step-*/state.pt"):
        state.write_bytes(b"")
    line = one_error_line(*fvla(args, capsys)[::2])
    assert f"checkpoint {ckpts / 'step-00000008'} is damaged" in line and f"Delete {run} to start this run over" in line


def test_import_lerobot_refuses_a_non_positive_resolution(tmp_path, capsys):
    code, _, err = fvla(["import-lerobot", tmp_path, tmp_path / "store", "--resolution", "0"], capsys)
    assert code == 2 and "Traceback" not in err and "argument --resolution: expected a positive integer, got 0" in err
    assert not (tmp_path / "store").exists()


def test_store_summary_prints_the_digest_it_is_asked_for_and_a_missing_store_is_one_line(store, tmp_path, capsys):
    import json

    from fvla_rl.data.store import EpisodeStore

    code, out, _ = fvla(["store-summary", store, "--digest", "--json"], capsys)
    assert code == 0 and json.loads(out)["digest"] == EpisodeStore.open(store).digest()
    code, out, _ = fvla(["store-summary", store, "--digest"], capsys)
    assert code == 0 and f"all {EpisodeStore.open(store).digest()['all']}" in out.splitlines()[-1]
    assert "digest" not in fvla(["store-summary", store, "--json"], capsys)[1]
    one_error_line(*fvla(["store-summary", tmp_path / "nothing", "--digest"], capsys)[::2])

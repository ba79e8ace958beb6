"""Robustness (fvla_rl/analysis/robustness.py, robustness_cli.py): the pixel perturbations (dtype, shape, determinism,
identity at zero strength, the noise's std, one jitter factor per clip and view), the metrics on tensors with
hand-computed values, and `fvla analyze robustness` on the tiny store and the (b)/(c)/(d) models of
tests/analysis/conftest.py."""

import json
import math
import re

import pytest
import torch

from fvla_rl.analysis import robustness

torch.set_num_threads(1)


def clip(b=2, t=5, v=2, r=16, seed=0):
    return torch.randint(0, 256, (b, t, v, 3, r, r), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


JITTER = robustness.DEFAULTS["jitter"]
ZERO = {"jitter": {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0, "hue": 0.0}, "noise": {"std": 0.0}}


@pytest.mark.parametrize("name", list(robustness.PERTURBATIONS))
def test_perturbations_keep_uint8_and_shape_and_change_the_pixels(name):
    for shape in ((2, 5, 2, 16, 16), (1, 1, 1, 8, 8)):
        x = clip(*shape)
        y = robustness.perturb(name, x, robustness.DEFAULTS[name], gen())
        assert y.dtype == torch.uint8 and y.shape == x.shape
        assert (y.float() - x.float()).abs().mean() > 1.0


@pytest.mark.parametrize("name", list(robustness.PERTURBATIONS))
def test_perturbations_are_deterministic_for_a_seed(name):
    x = clip()
    a = robustness.perturb(name, x, robustness.DEFAULTS[name], gen(3))
    assert torch.equal(a, robustness.perturb(name, x, robustness.DEFAULTS[name], gen(3)))
    assert not torch.equal(a, robustness.perturb(name, x, robustness.DEFAULTS[name], gen(4)))


@pytest.mark.parametrize("name", list(robustness.PERTURBATIONS))
def test_zero_strength_is_the_identity(name):
    x = clip()
    y = robustness.perturb(name, x, ZERO[name], gen())
    assert torch.equal(y, x) and y.data_ptr() != x.data_ptr()  # a copy, never the input itself


def test_noise_has_the_asked_std_before_clipping():
    x = torch.full(
        (2, 5, 2, 3, 32, 32), 128, dtype=torch.uint8
    )  # mid-grey: 0.05 * 255 = 12.75 levels stay far from 0 and 255
    for std in (0.02, 0.05):
        d = robustness.gaussian_noise(x, std, gen(1)).float() - 128.0
        assert d.min() > -127 and d.max() < 127  # nothing clipped
        # rounding to integers adds a variance of 1/12
        assert d.std().item() == pytest.approx(math.sqrt((255 * std) ** 2 + 1 / 12), rel=0.02)
        assert abs(d.mean().item()) < 0.1


def test_brightness_is_one_factor_per_clip_and_view_shared_over_frames():
    x = torch.full((3, 5, 2, 3, 8, 8), 180, dtype=torch.uint8)  # 1.4 * 180 < 255: never clipped
    y = robustness.color_jitter(x, brightness=0.4, contrast=0.0, saturation=0.0, hue=0.0, generator=gen(2)).float()
    factor = y / 180.0  # [B, T, V, 3, R, R]
    assert torch.all((factor - factor[:, :1]).abs() <= 0.01)  # the same over frames
    assert torch.all(factor.amin((1, 3, 4, 5)) >= 0.6 - 0.01) and torch.all(factor.amax((1, 3, 4, 5)) <= 1.4 + 0.01)
    per = factor[:, 0, :, 0, 0, 0]  # [B, V]
    assert per.unique().numel() >= 4  # differs between clips and views (two of six may round alike)


def test_contrast_saturation_and_hue_leave_a_uniform_grey_clip_alone():
    # a uniform grey has its own mean (contrast), is its own grey (saturation) and has no chroma (hue)
    x = torch.full((2, 5, 2, 3, 8, 8), 90, dtype=torch.uint8)
    y = robustness.color_jitter(x, brightness=0.0, contrast=0.4, saturation=0.4, hue=0.5, generator=gen())
    assert torch.equal(y, x)


def test_hue_rotation_keeps_luma_and_a_full_half_turn_moves_colour():
    x = torch.zeros(1, 1, 1, 3, 4, 4, dtype=torch.uint8)
    x[..., 0, :, :] = 160  # a muted red, inside the gamut under rotation
    x[..., 1, :, :] = 100
    x[..., 2, :, :] = 100
    y = robustness.color_jitter(x, 0.0, 0.0, 0.0, hue=0.5, generator=gen(5))
    luma = lambda z: (torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1) * z.float()[0, 0, 0]).sum(0)  # noqa: E731
    assert torch.allclose(luma(y), luma(x), atol=1.0)
    assert (y.float() - x.float()).abs().max() > 5


def test_out_of_range_strengths_and_bad_clips_are_value_errors():
    with pytest.raises(ValueError, match="std must be in"):
        robustness.gaussian_noise(clip(), -0.1)
    with pytest.raises(ValueError, match="hue must be in"):
        robustness.color_jitter(clip(), hue=0.7)
    with pytest.raises(ValueError, match="uint8 clip"):
        robustness.gaussian_noise(clip().float())


# --- metrics on constructed tensors


def test_an_identity_model_has_embedding_mse_zero_under_zero_perturbation_and_the_pixel_mse_under_noise():
    x = clip(b=4)
    identity = lambda c: c.float().flatten(2) / 255.0  # noqa: E731  an "encoder" that returns its input
    pred = torch.randn(4, 3, 2, generator=gen())
    target = torch.randn(4, 3, 2, generator=gen(1))
    m = robustness.robustness_metrics(
        identity(x), identity(robustness.perturb("noise", x, ZERO["noise"], gen())), pred, pred, target
    )
    assert m["embedding_mse"] == 0.0 and m["prediction_shift_mse"] == 0.0 and m["action_bias"] == 0.0
    assert m["origin_action_mse"] == m["noise_action_mse"] == pytest.approx(float((pred - target).pow(2).mean()))
    y = robustness.gaussian_noise(x, 0.05, gen())
    assert robustness.embedding_mse(identity(x), identity(y)) == pytest.approx(
        float(((y.float() - x.float()) / 255).pow(2).mean())
    )


def test_action_metrics_by_hand_with_a_masked_step():
    target = torch.zeros(2, 3, 2)
    clean = torch.ones(2, 3, 2)
    perturbed = clean.clone()
    perturbed[0] += 0.5
    perturbed[1] -= 0.5
    mask = torch.tensor([[True, True, True], [True, True, False]])
    clean[1, 2], perturbed[1, 2] = 100.0, -100.0  # garbage on the padded step: must not count
    m = robustness.action_metrics(clean, perturbed, target, mask)
    # valid elements: window 0 has 6 (each 1.5 from the target), window 1 has 4 (each 0.5)
    assert m["origin_action_mse"] == pytest.approx(1.0)
    assert m["noise_action_mse"] == pytest.approx((6 * 2.25 + 4 * 0.25) / 10)  # 1.45
    assert m["action_bias"] == pytest.approx(0.45)
    assert m["prediction_shift_mse"] == pytest.approx(0.25)
    assert m["mean_signed_shift"] == pytest.approx((6 * 0.5 - 4 * 0.5) / 10)  # 0.1
    # per-window paired differences 1.25 and -0.75: std sqrt(2), standard error 1
    assert m["action_bias_sem"] == pytest.approx(1.0)


def test_the_mean_chunk_baseline_by_hand():
    target = torch.tensor([[[0.0], [2.0]], [[2.0], [9.0]]])  # [N=2, H=2, A=1]; window 1's step 1 is padding
    mask = torch.tensor([[True, True], [True, False]])
    # mean chunk: step 0 -> 1, step 1 -> 2 (window 0 alone); squared errors 1, 0, 1 over the 3 valid steps
    assert robustness.mean_chunk_mse(target, mask) == pytest.approx(2 / 3)


def test_embedding_mse_and_spread_by_hand():
    clean = torch.zeros(2, 4, 3)
    clean[1] = 2.0
    perturbed = clean.clone()
    perturbed[0] = 1.0  # window 0 moves by 1 everywhere, window 1 not at all
    assert robustness.embedding_mse(clean, perturbed) == pytest.approx(0.5)
    assert robustness.embedding_spread(clean) == pytest.approx(4.0)  # the MSE between window 0 and window 1
    m = robustness.robustness_metrics(
        clean, perturbed, torch.zeros(2, 1, 1), torch.zeros(2, 1, 1), torch.zeros(2, 1, 1)
    )
    assert m["embedding_mse_relative"] == pytest.approx(0.5 / 4.0) and m["embedding_mse_sem"] == pytest.approx(0.5)
    three = torch.randn(5, 6, generator=gen())
    pairs = [float((three[i] - three[j]).pow(2).mean()) for i in range(5) for j in range(5) if i != j]
    assert robustness.embedding_spread(three) == pytest.approx(sum(pairs) / len(pairs))


def test_the_papers_action_bias_is_noise_minus_origin_action_mse():
    for column in robustness.PAPER_TABLE_14.values():
        assert column["action_bias"] == pytest.approx(
            column["noise_action_mse"] - column["origin_action_mse"], abs=1e-9
        )


# --- `fvla analyze robustness`


def run(argv, capsys):
    from fvla_rl.cli import main

    rc = main(["analyze", "robustness", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


COMMON = ["--horizon", 5, "--holdout-fraction", 0.4, "--stride", 2, "--windows", 24, "--batch-size", 8]


def test_robustness_command_gives_each_gating_variant_a_row_on_the_same_windows(models, variants, tmp_path, capsys):
    dirs = [variants[k] for k in ("motor_only", "split_no_gate", "full")]
    rc, out, err = run([*dirs, *COMMON, "--labels", "b,c,d", "--out", tmp_path], capsys)
    assert rc == 0, err
    report = json.loads((tmp_path / "robustness.json").read_text())
    assert set(report) >= {"command", "perturbations", "seed", "rows", "paper_table_14", "seconds_tokenize", "note"}
    assert report["command"].startswith("fvla analyze robustness ") and "--windows 24" in report["command"]
    assert report["perturbations"] == {"jitter": robustness.DEFAULTS["jitter"], "noise": robustness.DEFAULTS["noise"]}
    rows = report["rows"]
    assert [(r["label"], r["perturbation"]) for r in rows] == [(m, p) for m in "bcd" for p in ("jitter", "noise")]
    assert [r["ablation"] for r in rows[::2]] == ["motor_only", "split_no_gate", "full"]
    assert [r["variant"][:3] for r in rows[::2]] == ["(b)", "(c)", "(d)"]
    for r in rows:
        assert set(r) >= {
            "embedding_mse",
            "origin_action_mse",
            "noise_action_mse",
            "action_bias",
            "action_bias_sem",
            "prediction_shift_mse",
            "embedding_spread",
            "embedding_mse_relative",
            "windows",
            "normalizer",
            "mean_chunk_mse",
        }
        # held out: episodes 2 and 4 (split_episodes 0.4), 20 starts each at stride 2, 24 drawn
        assert (r["windows"], r["windows_available"], r["held_out_episodes"], r["chunk"]) == (24, 40, 2, [4, 7])
        assert r["embedding_mse"] > 0 and r["prediction_shift_mse"] > 0 and r["normalizer"] == "config.json extra"
        assert r["action_bias"] == pytest.approx(r["noise_action_mse"] - r["origin_action_mse"], abs=1e-7)
    assert rows[0]["embedding_shape"] == [16, 16] and rows[2]["embedding_shape"] == [
        8,
        16,
    ]  # motor-only keeps all N tokens
    # the same windows for all three: the origin action MSE differs only by model, never by perturbation
    for i in (0, 2, 4):
        assert rows[i]["origin_action_mse"] == rows[i + 1]["origin_action_mse"]
    md = (tmp_path / "robustness.md").read_text()
    assert all(re.search(rf"\| {p} \| {m} \| \({m}\)", md) for m in "bcd" for p in ("jitter", "noise"))
    assert "LAPA-style" in md and "0.3047" in md and "| b |" in out and "wrote" in out
    assert (tmp_path / "perturbations.png").stat().st_size > 5000


def test_zero_strengths_leave_embeddings_and_flow_samples_unchanged(models, variants, tmp_path, capsys):
    zero = ["--brightness", 0, "--contrast", 0, "--saturation", 0, "--hue", 0, "--noise-std", 0]
    teacher = models[1]  # records no normaliser: the store's statistics stand in
    rc, _, err = run([variants["full"], variants["motor_only"], teacher, *COMMON, *zero, "--out", tmp_path], capsys)
    assert rc == 0, err
    rows = json.loads((tmp_path / "robustness.json").read_text())["rows"]
    assert len(rows) == 6 and rows[0]["head"] == "flow"
    for r in rows:
        # the flow head (full) samples clean and "perturbed" chunks from the same noise: exactly the same chunks
        assert r["embedding_mse"] == 0.0 and r["prediction_shift_mse"] == 0.0 and r["action_bias"] == 0.0, r
        assert r["origin_action_mse"] > 0
    assert rows[4]["normalizer"].startswith("store statistics (quantile")


def test_perturbed_tokens_do_not_depend_on_the_batch_size(models, variants):
    from fvla_rl.analysis import loading, robustness_cli

    entry = loading.open_entry(str(variants["full"]), "d", None, 2, 5, None, kinds=("jvpm",))
    _, tok = loading.load_tokenizer(entry)
    starts = torch.tensor([0, 2, 40, 42, 80])
    settings = {"noise": {"std": 0.1}}
    a, sample = robustness_cli.clip_tokens(entry, tok, starts, settings, seed=0, batch_size=5)
    b, _ = robustness_cli.clip_tokens(entry, tok, starts, settings, seed=0, batch_size=2)
    torch.testing.assert_close(a["noise"], b["noise"])
    assert not torch.allclose(a["noise"], a["clean"]) and sample["clean"].shape == (5, 2, 3, 32, 32)
    c, _ = robustness_cli.clip_tokens(entry, tok, starts, settings, seed=1, batch_size=5)
    assert not torch.allclose(a["noise"], c["noise"])  # --seed picks other perturbations


def test_robustness_command_errors_are_one_line_with_exit_2(models, variants, tmp_path, capsys):
    import shutil

    _, teacher, student, _ = models
    lost = tmp_path / "lost"
    shutil.copytree(variants["full"], lost)
    cfg = json.loads((lost / "config.json").read_text())
    cfg["extra"]["tokenizer_dir"] = str(tmp_path / "no-tokenizer")
    (lost / "config.json").write_text(json.dumps(cfg))
    cases = [
        ([tmp_path / "nothing", "--out", tmp_path], "no fvla_rl model at"),
        ([student, "--out", tmp_path], "holds a 'student' model, expected a 'jvpm' model"),
        ([lost, "--horizon", 5, "--out", tmp_path], "was pretrained with the tokenizer .* which does not load"),
        # one held-out episode (the last), a window every 8 frames: 0, 8, .., 32
        ([teacher, "--horizon", 5, "--stride", 8, "--out", tmp_path], "only 5 held-out windows .* at least 8"),
        ([teacher, "--horizon", 9, "--out", tmp_path], "makes 24 tokens of width 48 of a 9-frame clip .* reads 16"),
        ([teacher, "--horizon", 5, "--perturbations", "jitter,blur", "--out", tmp_path], "--perturbations must name"),
        ([teacher, "--horizon", 5, "--noise-std", -1, "--out", tmp_path], "std must be in \\[0, 1\\]"),
        ([teacher, teacher, "--labels", "one", "--out", tmp_path], "--labels names 1 models"),
    ]
    for argv, message in cases:
        rc, _, err = run(argv, capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and re.search(message, err), (argv, err)

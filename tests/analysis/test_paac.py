"""PAAC (fvla_rl/analysis/paac.py): DTW against a brute-force enumeration of alignment paths, the
median-heuristic kernel by hand, the vectorised matrix against the pairwise DTW, and neighbour consistency
on embeddings built to be aligned with the actions or not."""

import math
import statistics

import numpy as np
import pytest
import torch

from fvla_rl.analysis import paac

torch.set_num_threads(1)


def brute_force_dtw(a, b) -> float:
    """Min over every monotone path (0,0) -> (T-1,T'-1) with steps (1,0), (0,1), (1,1) of the summed squared
    distances."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    best = math.inf

    def walk(i, j, total):
        nonlocal best
        total += float(((a[i] - b[j]) ** 2).sum())
        if (i, j) == (len(a) - 1, len(b) - 1):
            best = min(best, total)
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < len(a) and j + dj < len(b):
                walk(i + di, j + dj, total)

    walk(0, 0, 0.0)
    return best


def test_dtw_equals_the_minimum_over_every_monotone_alignment_path():
    g = torch.Generator().manual_seed(0)
    for t, t2 in ((1, 1), (2, 3), (3, 3), (4, 2), (4, 4)):
        a, b = torch.randn(t, 3, generator=g), torch.randn(t2, 3, generator=g)
        assert paac.dtw_distance(a, b) == pytest.approx(brute_force_dtw(a, b), rel=1e-12, abs=1e-12)
        assert paac.dtw_distance(a, b) == pytest.approx(paac.dtw_distance(b, a), rel=1e-12)


def test_a_slower_execution_of_the_same_motion_has_dtw_zero_but_not_l2_zero():
    p = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, -1.0], [0.5, 3.0]])
    early = p[[0, 1, 2, 3, 3, 3]]  # the motion, then holding the last command
    late = p[[0, 0, 0, 1, 2, 3]]  # the same motion, started later
    stretched = p.repeat_interleave(2, dim=0)  # half speed: 8 steps
    assert (early - late).pow(2).sum() > 10  # misaligned step by step
    assert paac.dtw_distance(early, late) == 0.0 and brute_force_dtw(early, late) == 0.0
    assert paac.dtw_distance(p, stretched) == 0.0
    assert paac.dtw_matrix(torch.stack([early, late]))[0, 1] == pytest.approx(0.0, abs=1e-12)
    # a different motion is not free
    assert paac.dtw_distance(early, p.flip(0)[[0, 1, 2, 3, 3, 3]]) > 1.0


def test_paac_kernel_uses_the_median_of_root_dtw_over_distinct_pairs():
    # one-step chunks: DTW is the squared distance, so every number is checked by hand
    chunks = torch.tensor([[[0.0]], [[1.0]], [[3.0]], [[6.0]]])
    d = paac.dtw_matrix(chunks)
    want = torch.tensor([[0, 1, 9, 36], [1, 0, 4, 25], [9, 4, 0, 9], [36, 25, 9, 0]], dtype=torch.float64)
    torch.testing.assert_close(d, want)
    # sqrt over i != j: 1, 3, 6, 2, 5, 3 (each twice) -> median 3
    assert (
        paac.median_bandwidth(d)
        == 3.0
        == statistics.median(math.sqrt(x) for x in want[~torch.eye(4, dtype=torch.bool)].tolist())
    )
    s = paac.paac_matrix(d)
    assert s[0, 1] == pytest.approx(math.exp(-1 / 18)) and s[0, 3] == pytest.approx(math.exp(-36 / 18))
    assert s[2, 3] == pytest.approx(math.exp(-9 / 18)) and torch.all(s.diagonal() == 1) and torch.equal(s, s.T)


def test_paac_kernel_of_three_chunks_matches_the_median_recomputed_by_hand():
    g = torch.Generator().manual_seed(3)
    chunks = torch.randn(3, 5, 2, generator=g)
    pairs = {(i, j): paac.dtw_distance(chunks[i], chunks[j]) for i in range(3) for j in range(3) if i != j}
    sigma = statistics.median(math.sqrt(v) for v in pairs.values())  # three distinct values: the middle one
    s = paac.paac_matrix(paac.dtw_matrix(chunks))
    for (i, j), v in pairs.items():
        assert s[i, j] == pytest.approx(math.exp(-v / (2 * sigma**2)), rel=1e-12)


def test_identical_chunks_make_the_bandwidth_zero_and_that_is_a_clear_error():
    with pytest.raises(ValueError, match="median of the pairwise DTW distances is 0"):
        paac.paac_matrix(paac.dtw_matrix(torch.zeros(4, 3, 2)))


@pytest.mark.parametrize("block_pairs", [16384, 7, 1])
def test_dtw_matrix_equals_the_pairwise_dtw(block_pairs):
    g = torch.Generator().manual_seed(1)
    chunks = torch.randn(9, 16, 7, generator=g)
    d = paac.dtw_matrix(chunks, block_pairs=block_pairs)
    want = torch.tensor([[paac.dtw_distance(a, b) for b in chunks] for a in chunks], dtype=torch.float64)
    torch.testing.assert_close(d, want, rtol=1e-10, atol=1e-10)


def clustered_chunks(n=48, clusters=6, seed=0):
    """Chunks ``[n, 8, 3]`` of a few motion primitives with noise and random timing offsets, and their cluster ids."""
    g = torch.Generator().manual_seed(seed)
    protos = torch.randn(clusters, 12, 3, generator=g).cumsum(1) * 0.3
    ids = torch.arange(n) % clusters
    shift = torch.randint(0, 4, (n,), generator=g)
    chunks = torch.stack([protos[c, s : s + 8] for c, s in zip(ids.tolist(), shift.tolist())])
    return chunks + 0.05 * torch.randn(chunks.shape, generator=g), ids


def test_embeddings_equal_to_the_actions_have_more_consistent_neighbours_than_shuffled_ones():
    chunks, _ = clustered_chunks()
    s = paac.paac_matrix(paac.dtw_matrix(chunks))
    aligned = paac.consistency_summary(chunks, s, k=3, generator=torch.Generator().manual_seed(0))
    perm = torch.randperm(len(chunks), generator=torch.Generator().manual_seed(1))
    shuffled = paac.consistency_summary(chunks[perm], s, k=3, generator=torch.Generator().manual_seed(0))
    assert aligned["scores"].shape == (len(chunks) * 3,)
    assert aligned["mean"] > shuffled["mean"] + 0.2 and aligned["mean"] > aligned["chance_mean"] + 0.2
    assert aligned["oracle_mean"] >= aligned["mean"]
    assert abs(shuffled["mean"] - shuffled["chance_mean"]) < 0.15  # shuffled is chance-like
    assert aligned["spearman"] > 0.5 > abs(shuffled["spearman"])
    assert aligned["pearson"] > shuffled["pearson"]
    torch.testing.assert_close(paac.neighbour_consistency(chunks, s, k=3), aligned["scores"])


def test_neighbours_exclude_the_target_itself_and_excluded_pairs():
    s = torch.tensor(
        [[1.0, 0.9, 0.2, 0.1], [0.9, 1.0, 0.3, 0.4], [0.2, 0.3, 1.0, 0.5], [0.1, 0.4, 0.5, 1.0]], dtype=torch.float64
    )
    emb = torch.tensor([[1.0, 0.0], [0.99, 0.1], [0.0, 1.0], [0.1, 0.99]])
    # nearest by cosine, never itself: 0 -> 1, 1 -> 0, 2 -> 3, 3 -> 2
    torch.testing.assert_close(
        paac.neighbour_consistency(emb, s, k=1), torch.tensor([0.9, 0.9, 0.5, 0.5], dtype=torch.float64)
    )
    pair = torch.tensor(
        [[0, 1, 1, 1], [1, 0, 1, 1], [1, 1, 0, 1], [1, 1, 1, 0]], dtype=torch.bool
    )  # 0-1 and 2-3 excluded
    got = paac.neighbour_consistency(emb, s, k=1, exclude=~pair)
    torch.testing.assert_close(got, torch.tensor([0.9, 0.9, 0.5, 0.5], dtype=torch.float64))  # only one candidate each
    same = torch.tensor([[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1]], dtype=torch.bool)  # two "episodes"
    got = paac.neighbour_consistency(emb, s, k=2, exclude=same)
    assert set(got.view(4, 2)[0].tolist()) == {0.2, 0.1}
    with pytest.raises(ValueError, match="fewer than k=3 candidate"):
        paac.neighbour_consistency(emb, s, k=3, exclude=same)


def test_random_neighbours_are_distinct_never_the_target_and_reproducible():
    chunks, _ = clustered_chunks(n=20)
    s = paac.paac_matrix(paac.dtw_matrix(chunks))
    r = paac.random_neighbour_scores(s, k=19, generator=torch.Generator().manual_seed(5))
    # k = N-1 draws every other window once: each row's scores are its off-diagonal row of S
    off = s[~torch.eye(20, dtype=torch.bool)].view(20, 19)
    torch.testing.assert_close(r.view(20, 19).sort(1).values, off.sort(1).values)
    a = paac.random_neighbour_scores(s, 3, torch.Generator().manual_seed(5))
    assert torch.equal(a, paac.random_neighbour_scores(s, 3, torch.Generator().manual_seed(5)))


def test_mean_pooling_compares_token_averages():
    tokens = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]]])  # same tokens, other order
    assert paac.cosine_matrix(tokens, "mean")[0, 1] == pytest.approx(1.0)
    assert paac.cosine_matrix(tokens, "flatten")[0, 1] == pytest.approx(0.0)


def average_ranks(values: list[float]) -> list[float]:
    """Rank = how many values are smaller + half of the other equal ones (ties share their mean rank)."""
    return [sum(v < x for v in values) + (sum(v == x for v in values) - 1) / 2 for x in values]


def test_spearman_is_the_correlation_of_average_ranks_with_ties():
    g = torch.Generator().manual_seed(2)
    cos = torch.randn(12, 12, generator=g, dtype=torch.float64)
    cos = (cos + cos.T).round(decimals=0)  # many ties
    s = torch.rand(12, 12, generator=g, dtype=torch.float64)
    s = s + s.T
    got = paac.similarity_correlation(cos, s)
    i, j = torch.triu_indices(12, 12, 1)
    x, y = cos[i, j].tolist(), s[i, j].tolist()
    assert len(set(x)) < len(x) / 4
    assert got["spearman"] == pytest.approx(np.corrcoef(average_ranks(x), average_ranks(y))[0, 1], rel=1e-10)
    assert got["pearson"] == pytest.approx(np.corrcoef(x, y)[0, 1], rel=1e-10)
    same = (torch.arange(12) // 4)[:, None] == (torch.arange(12) // 4)[None, :]  # three "episodes" of 4
    cross = [n for n, (a, b) in enumerate(zip(i.tolist(), j.tolist())) if a // 4 != b // 4]
    got = paac.similarity_correlation(cos, s, exclude=same)
    assert got["pearson"] == pytest.approx(np.corrcoef([x[n] for n in cross], [y[n] for n in cross])[0, 1], rel=1e-10)


def test_density_integrates_to_one_on_the_unit_interval():
    grid = np.linspace(0, 1, 2001)
    for values in ([0.98, 0.99, 1.0, 0.97], np.random.default_rng(0).uniform(0, 1, 200), [0.5] * 10):
        assert np.trapz(paac.density(values, grid), grid) == pytest.approx(1.0, abs=0.01)


# --- `fvla analyze paac`: the command on the tiny store and models of tests/analysis/conftest.py (fixture `models`)


def run(argv, capsys):
    from fvla_rl.cli import main

    rc = main(["analyze", "paac", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_paac_command_compares_teacher_and_student_on_the_same_held_out_windows(models, tmp_path, capsys):
    import json

    store, teacher, student, _ = models
    rc, out, err = run(
        [
            teacher,
            student,
            "--store",
            store,
            "--horizon",
            5,
            "--windows",
            24,
            "--holdout-fraction",
            0.4,
            "--stride",
            2,
            "--labels",
            "M_f,F_a",
            "--out",
            tmp_path,
        ],
        capsys,
    )
    assert rc == 0, err
    report = json.loads((tmp_path / "paac.json").read_text())
    assert report["command"].startswith("fvla analyze paac ") and "--windows 24" in report["command"]
    t, s = report["models"]
    assert (t["label"], t["embedding"], s["label"], s["embedding"]) == ("M_f", "M_f", "F_a", "F_a")
    # held out: episodes 2 and 4 (split_episodes 0.4); a window every 2 frames whose 4-step chunk is inside: 19 each
    assert t["held_out_episodes"] == 2 and t["windows_available"] == 38 and t["windows"] == 24 and t["stride"] == 2
    assert t["embedding_shape"] == [8, 16] and s["embedding_shape"] == [6, 16] and t["chunk"] == [4, 7]
    # the same windows, so the same PAAC matrix and the same random neighbours: only the embeddings differ
    assert (t["sigma"], t["chance_mean"], t["oracle_mean"]) == (s["sigma"], s["chance_mean"], s["oracle_mean"])
    for row in (t, s):
        assert 0 < row["chance_mean"] < row["oracle_mean"] <= 1 and 0 < row["top_k_mean"] <= row["oracle_mean"]
        assert -1 <= row["spearman"] <= 1 and row["sigma"] > 0
        assert set(row["other_episodes"]) >= {"top_k_mean", "chance_mean"}
    assert (tmp_path / "paac.png").stat().st_size > 5000
    assert "top-3 PAAC mean" in out and "wrote" in out


def test_paac_command_errors_are_one_line_with_exit_2(models, tmp_path, capsys):
    store, teacher, student, bare = models
    cases = [
        ([tmp_path / "nothing", "--out", tmp_path], "no fvla_rl model at"),
        ([student, "--out", tmp_path], "does not record the episode store .* pass --store"),
        ([teacher, "--store", bare, "--horizon", 5, "--out", tmp_path], "no latent cache .* `fvla tokenizer store="),
        # one held-out episode (the last), a window every 4 frames: 0, 4, .., 36
        ([teacher, "--horizon", 5, "--stride", 4, "--out", tmp_path], "only 10 held-out windows .* at least 16"),
        (
            [teacher, "--horizon", 5, "--stride", 3, "--holdout-fraction", 0.4, "--out", tmp_path],
            "lacks 12 of the 26 windows .* pass --stride 2",
        ),  # 0, 3, .., 36 in two episodes; the cache holds the even ones
        ([teacher, student, "--labels", "one", "--out", tmp_path], "--labels names 1 models"),
    ]
    import re

    for argv, message in cases:
        rc, _, err = run(argv, capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and re.search(message, err), (argv, err)


def test_analyze_without_an_analysis_lists_them(capsys):
    from fvla_rl.cli import main

    assert main(["analyze"]) == 2 and "fvla analyze {paac,robustness,views}" in capsys.readouterr().err


def test_teacher_embeddings_are_m_f_of_the_cached_tokens_and_chunks_the_stores_actions(models):
    from fvla_rl import keys
    from fvla_rl.analysis import paac_cli
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models.teacher import Teacher

    store, teacher, _, _ = models
    entry = paac_cli.open_entry(str(teacher), "t", None, None, 5, None)  # the store from extra.store
    es = paac_cli.embed(entry, 16, seed=1, holdout_fraction=0.4, batch_size=5)
    rows = torch.tensor(es.windows)
    _, cache = paac_cli.teacher_source(entry)
    want = Teacher.from_pretrained(teacher)(cache.get(rows)[keys.CLIP_TOKENS])
    torch.testing.assert_close(es.embeddings, want)
    actions = EpisodeStore.open(store).column(keys.ACTION)
    torch.testing.assert_close(es.chunks, torch.stack([actions[r : r + 4] for r in rows.tolist()]))
    assert set(es.episode.tolist()) <= {2, 4} and es.info["stride"] == 2  # held out; the cache's stride
    again = paac_cli.embed(entry, 16, seed=1, holdout_fraction=0.4, batch_size=16)
    assert again.windows == es.windows  # the seed picks the windows


def test_a_model_inside_a_run_takes_its_runs_split_and_horizon_and_name(models, tmp_path):
    import json
    import shutil

    from fvla_rl.analysis import paac_cli

    store, teacher, _, _ = models
    run_dir = tmp_path / "wjvpm"
    shutil.copytree(teacher, run_dir / "model")
    (run_dir / "config.json").write_text(json.dumps({"store": str(store), "horizon": 5, "frames": None}))
    (run_dir / "split.json").write_text(json.dumps({"train_episodes": [0, 1, 2], "held_out_episodes": [3, 4]}))
    entry = paac_cli.open_entry(str(run_dir / "model"), "x", None, None, None, None)
    assert (entry.run, entry.horizon) == (run_dir, 5)
    es = paac_cli.embed(entry, 16, seed=0, holdout_fraction=None, batch_size=16)
    assert set(es.episode.tolist()) == {3, 4} and es.info["held_out_from"] == str(run_dir / "split.json")
    assert paac_cli.default_labels([str(run_dir / "model"), str(teacher)]) == ["wjvpm", "teacher"]

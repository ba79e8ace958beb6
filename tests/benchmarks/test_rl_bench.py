"""`fvla bench rl` on the real simulator: the quick run prints both PPO modes' phase tables, the four env rates (raw
env loops, collectors alone, PPO sync and async) and their ratios."""

import re

import pytest

from fvla_rl.benchmarks.rl import main
from tests.benchmarks.rounding import ratio_allowed


@pytest.mark.slow  # raw env loops, the collectors alone, then the rl stage twice, on 2 Ray workers (~3-5 min)
def test_quick_run_prints_the_phases_the_rates_and_their_ratios(capsys):
    main(["--quick"])
    out = capsys.readouterr().out
    phases = re.findall(r"\| (collect|learn|sync) \| ([\d.]+) \|", out)
    assert [name for name, _ in phases] == ["collect", "learn", "sync"] * 2  # sync mode, then async
    sync_mode, async_mode = phases[:3], phases[3:]
    assert all(float(sec) > 0 for name, sec in sync_mode if name != "sync")
    # async: learning takes time; the wait for the next batch can print 0.00 (it was collected while learning)
    assert float(async_mode[1][1]) > 0 and float(async_mode[0][1]) >= 0
    alone = float(re.search(r"\| collectors alone \| ([\d.]+) \|", out).group(1))
    ppo = float(re.search(r"\| PPO loop \| ([\d.]+) \|", out).group(1))
    ratio = float(re.search(r"ratio PPO/collectors = ([\d.]+)", out).group(1))
    raw = float(re.search(r"\| raw env loops \(no policy\) \| ([\d.]+) \|", out).group(1))
    fast = float(re.search(r"\| PPO loop, async \(\d+ stale batches\) \| ([\d.]+) \|", out).group(1))
    assert alone > 0 and ppo > 0 and raw > 0 and fast > 0
    # the printed rates are rounded to 0.1 env frames/s, the ratios to 0.01
    printed = {
        "PPO/collectors": (ratio, ppo, alone),
        "PPO/raw env": (float(re.search(r"ratio PPO/raw env = ([\d.]+)", out).group(1)), ppo, raw),
        "async/sync": (float(re.search(r"ratio async/sync = ([\d.]+)", out).group(1)), fast, ppo),
    }
    for name, (r, num, den) in printed.items():
        lo, hi = ratio_allowed(num, den, rate_step=0.1)
        assert lo <= r <= hi, f"ratio {name} = {r} is not {num} / {den} within rounding"

"""`fvla bench rl` on the real simulator: the quick run prints the phase table, both env rates and their ratio."""

import re

import pytest

from fvla_rl.benchmarks.rl import main


@pytest.mark.slow  # the collectors alone, then the rl stage, on 2 Ray workers with ManiSkill envs (~2-4 min)
def test_quick_run_prints_the_phases_both_rates_and_their_ratio(capsys):
    main(["--quick"])
    out = capsys.readouterr().out
    phases = dict(re.findall(r"\| (collect|learn|sync) \| ([\d.]+) \|", out))
    assert set(phases) == {"collect", "learn", "sync"} and float(phases["collect"]) > 0 and float(phases["learn"]) > 0
    alone = float(re.search(r"\| collectors alone \| ([\d.]+) \|", out).group(1))
    ppo = float(re.search(r"\| PPO loop \| ([\d.]+) \|", out).group(1))
    ratio = float(re.search(r"ratio PPO/collectors = ([\d.]+)", out).group(1))
    assert alone > 0 and ppo > 0
    assert ratio == pytest.approx(ppo / alone, rel=0.05)  # the printed rates are rounded to 0.1

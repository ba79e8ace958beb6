"""`fvla bench evaluate` on the real simulator: the quick run evaluates the same episodes with 1 and 2 Ray
workers and prints both rates and their ratio."""

import re

import pytest

from fvla_rl.benchmarks.evaluate import main
from tests.benchmarks.rounding import ratio_allowed


@pytest.mark.slow  # two evaluations on Ray workers with ManiSkill envs (~1-5 min on 2 shared cores)
def test_quick_run_prints_both_rates_and_the_ratio_for_the_same_episodes(capsys):
    main(["--quick"])
    out = capsys.readouterr().out
    rates = re.findall(r"\| (\d) Ray workers? \| [\d.]+ \| ([\d.]+) \|", out)
    assert [w for w, _ in rates] == ["1", "2"] and all(float(r) > 0 for _, r in rates)
    assert "same episodes with 1 and 2 workers: yes" in out
    ratio = float(re.search(r"ratio 2w/1w = ([\d.]+)", out).group(1))
    # the rates printed to 3 decimals, the ratio to 2 (at 0.010 episodes/s each, a printed 0.95 is right)
    lo, hi = ratio_allowed(float(rates[1][1]), float(rates[0][1]), rate_step=0.001)
    assert lo <= ratio <= hi
    steady = re.search(
        r"steady state .*: 1 worker ([\d.]+), 2 workers ([\d.]+) episodes/s; ratio 2w/1w = ([\d.]+)", out
    )
    assert steady and float(steady.group(1)) > 0 and float(steady.group(2)) > 0

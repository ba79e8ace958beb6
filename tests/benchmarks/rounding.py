"""What a benchmark's printed ratio can be, given the rounded rates printed beside it."""


def ratio_allowed(num: float, den: float, rate_step: float, ratio_step: float = 0.01) -> tuple[float, float]:
    """The interval a ratio of the true rates, printed to ``ratio_step``, lies in when the rates were printed as
    ``num`` and ``den`` rounded to ``rate_step``: each rate within half a step, the ratio within half of its own.
    A fixed relative tolerance instead fails on a loaded machine, where the rates are a few steps large."""
    h = rate_step / 2
    assert den > h, f"the denominator rate {den} is within rounding of 0: nothing to check"
    return (num - h) / (den + h) - ratio_step / 2, (num + h) / (den - h) + ratio_step / 2

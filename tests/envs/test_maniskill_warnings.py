"""ManiSkill's two known-harmless warnings are replaced by one line of ours saying what is used."""

import logging

import pytest


@pytest.mark.slow
def test_known_harmless_maniskill_warnings_are_replaced_by_one_line(capfd, caplog):
    from fvla_rl.envs.maniskill import _say_what_is_used, make_gym_env, software_rendering

    _say_what_is_used.cache_clear()  # another test may have built an env in this process already
    caplog.set_level(logging.INFO, logger="fvla_rl.envs.maniskill")
    for _ in range(2):
        make_gym_env("PickCube", obs_mode="state").close()
    err = capfd.readouterr().err
    assert "is not in the task's list of supported robots" not in err
    assert "Falling back to" not in err
    ours = [r.getMessage() for r in caplog.records if r.name == "fvla_rl.envs.maniskill"]
    assert len(ours) == 1 and "panda_wristcam" in ours[0]
    assert ("in software" in ours[0]) == software_rendering()

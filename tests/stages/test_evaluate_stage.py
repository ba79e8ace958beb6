"""The `evaluate` stage on the real simulator: a saved policy directory, closed-loop episodes with chunked
execution, results with intervals, videos, determinism for the same seeds, and the seed-overlap guard."""

import json

import pytest

from fvla_rl.data.store import EpisodeStore, StoreMeta
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.collectors.evaluation import compare_results, fisher_exact, format_comparison
from fvla_rl.stages.evaluate import EvaluateConfig, evaluate, wilson_interval
from tests.models.conftest import tiny_student
from tests.models.test_policy import env_units


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("policy") / "model"
    norm, *_ = env_units()
    FutureVLAPolicy(tiny_student("flow").eval(), norm).save(d)  # a flow head: its sampling noise must be seeded
    return d


def cfg(policy_dir, run_root, **kw):
    base = dict(
        policy=str(policy_dir),
        store=None,
        tasks=["PushCube"],
        resolution=32,
        episodes_per_task=2,
        execute_steps=4,
        max_steps=12,
        workers=0,
        videos_per_task=1,
        run_root=str(run_root),
        progress=False,
    )
    return EvaluateConfig(**{**base, **kw})


def test_wilson_interval_is_sensible_at_the_extremes():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0 and 0.2 < hi < 0.35
    lo, hi = wilson_interval(5, 10)
    assert lo < 0.5 < hi and abs((lo + hi) / 2 - 0.5) < 1e-9


def test_fisher_exact_matches_the_tea_tasting_table_and_scipy():
    # Fisher's lady tasting tea: 3 of 4 against 1 of 4, two-sided p = 34/70
    assert fisher_exact(3, 4, 1, 4) == pytest.approx(34 / 70)
    assert fisher_exact(5, 10, 5, 10) == pytest.approx(1.0)
    assert fisher_exact(0, 50, 50, 50) < 1e-20
    stats = pytest.importorskip("scipy.stats")  # a second, independent route
    for k1, n1, k2, n2 in [(15, 50, 20, 50), (15, 50, 26, 50), (2, 20, 7, 20), (0, 10, 3, 12), (9, 9, 1, 30)]:
        expected = stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue
        assert fisher_exact(k1, n1, k2, n2) == pytest.approx(expected, rel=1e-9)
    with pytest.raises(ValueError, match=r"\[0, n\]"):
        fisher_exact(11, 10, 0, 10)


def test_compare_results_gives_points_and_p_per_task_and_overall():
    def results(k, n):
        task = {"successes": k, "episodes": n, "success_rate": k / n}
        return {"tasks": {"PickCube-v1": task}, "overall": dict(task)}

    gain = compare_results(results(15, 50), results(20, 50))
    assert set(gain) == {"PickCube-v1", "overall"}
    assert gain["overall"]["before"] == [15, 50] and gain["overall"]["after"] == [20, 50]
    assert gain["overall"]["points"] == pytest.approx(10.0)
    assert gain["overall"]["fisher_p"] == pytest.approx(fisher_exact(15, 50, 20, 50))
    assert "15/50 -> 20/50  (+10 points, Fisher p = " in format_comparison(gain)


@pytest.mark.slow
def test_evaluation_is_reproducible_and_writes_results_and_videos(policy_dir, tmp_path):
    a = evaluate(cfg(policy_dir, tmp_path / "a"))
    b = evaluate(cfg(policy_dir, tmp_path / "b"))
    runs = a["tasks"]["PushCube-v1"]["runs"]
    assert [r["seed"] for r in runs] == [100000, 100001]
    assert runs == b["tasks"]["PushCube-v1"]["runs"]  # same seeds and settings: same episodes
    assert all(r["length"] == 12 or r["success"] for r in runs)  # cut at max_steps unless it succeeded
    assert runs[0]["ret"] != runs[1]["ret"]  # other seeds, other scenes
    for r in runs:  # how far each episode got, read from the scene: the TCP starts away from the cube
        assert 0 < r["progress"]["tcp_to_object_min"] < 1 and r["progress"]["object_to_goal_final"] >= 0
    saved = json.loads((tmp_path / "a" / "evaluate" / "default" / "results.json").read_text())
    assert saved["overall"]["episodes"] == 2 and len(saved["overall"]["ci95"]) == 2
    videos = list((tmp_path / "a" / "evaluate" / "default" / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["PushCube-v1_seed100000.mp4"] and videos[0].stat().st_size > 1000


def test_seeds_of_the_training_store_are_refused_unless_asked_for(policy_dir, tmp_path, make_episode):
    store = EpisodeStore.create(
        tmp_path / "store", StoreMeta(resolution=32, control_mode="pd_ee_delta_pose", max_frames=100)
    )
    store.append_episode(make_episode(10, resolution=32), task="PushCube-v1", seed=100001)
    store.close()
    with pytest.raises(ValueError, match="overlap.*100001"):
        evaluate(cfg(policy_dir, tmp_path, store=str(tmp_path / "store"), tasks=[]))


def test_a_directory_that_is_not_a_policy_is_refused_before_any_worker_starts(tmp_path):
    from fvla_rl.models.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="no fvla_rl model"):
        evaluate(cfg(tmp_path / "nothing", tmp_path))


@pytest.fixture(scope="module")
def mixture_policy_dir(tmp_path_factory):
    """A policy trained on two stores: ManiSkill PushCube (env units of env_units) and a LeRobot task."""
    from fvla_rl.models.normalizer import Normalizer, StoreNormalizers

    d = tmp_path_factory.mktemp("mixpolicy") / "model"
    norm, *_ = env_units()
    other = Normalizer.from_stats("mean_std", {"mean": [50.0] * 7, "std": [1.0] * 7})
    norms = StoreNormalizers(
        [norm, other], ["maniskill", "libero"], [0.7, 0.3], [["PushCube-v1"], ["pick_up_the_cube"]]
    )
    FutureVLAPolicy(tiny_student("flow").eval(), norms).save(d)
    return d


def test_a_mixture_policy_on_a_task_of_none_of_its_stores_is_refused_before_any_worker_starts(
    mixture_policy_dir, tmp_path
):
    with pytest.raises(ValueError, match="PullCube-v1.*in none of the stores.*normalizer_store="):
        evaluate(cfg(mixture_policy_dir, tmp_path, tasks=["PullCube"]))


@pytest.mark.slow
def test_a_mixture_policy_acts_with_the_statistics_of_the_tasks_store(mixture_policy_dir, policy_dir, tmp_path):
    # PushCube is the ManiSkill store's task, so the episode is the one with that store's statistics forced, and
    # not the one with libero's (a mean of 50 moves the arm elsewhere)
    a = evaluate(cfg(mixture_policy_dir, tmp_path / "a", episodes_per_task=1, videos_per_task=0))
    forced = evaluate(
        cfg(mixture_policy_dir, tmp_path / "b", episodes_per_task=1, videos_per_task=0, normalizer_store="maniskill")
    )
    assert a["tasks"]["PushCube-v1"]["runs"] == forced["tasks"]["PushCube-v1"]["runs"]
    other = evaluate(
        cfg(mixture_policy_dir, tmp_path / "c", episodes_per_task=1, videos_per_task=0, normalizer_store="libero")
    )
    assert other["tasks"]["PushCube-v1"]["runs"] != a["tasks"]["PushCube-v1"]["runs"]


@pytest.mark.slow
def test_temporal_ensembling_acts_every_step_and_each_episode_starts_afresh(policy_dir, tmp_path):
    """With ``temporal_ensemble`` the worker's cached policy is reset per episode: the second of two episodes equals
    the same seed evaluated alone. Its actions are the ensemble's, not the newest chunk's first step."""
    kw = dict(execute_steps=1, max_steps=12, videos_per_task=0)
    both = evaluate(cfg(policy_dir, tmp_path / "both", temporal_ensemble=0.01, **kw))["tasks"]["PushCube-v1"]["runs"]
    alone = evaluate(
        cfg(policy_dir, tmp_path / "alone", temporal_ensemble=0.01, seed=100001, episodes_per_task=1, **kw)
    )
    assert alone["tasks"]["PushCube-v1"]["runs"] == both[1:]
    assert all(r["length"] == 12 or r["success"] for r in both)
    plain = evaluate(cfg(policy_dir, tmp_path / "plain", **kw))["tasks"]["PushCube-v1"]["runs"]
    assert [r["ret"] for r in plain] != [r["ret"] for r in both]
    saved = json.loads((tmp_path / "both" / "evaluate" / "default" / "results.json").read_text())
    assert saved["config"]["temporal_ensemble"] == 0.01 and saved["config"]["execute_steps"] == 1


@pytest.mark.slow
def test_the_episode_limit_reaches_the_env_and_is_recorded(policy_dir, tmp_path):
    """``max_steps`` is the env's time limit: a random-weight policy never succeeds, so every episode runs to it.
    At 100 the episodes run past ManiSkill's registered 50 (the limit was once silently dropped), and every
    result records the limit it was measured at."""
    res = evaluate(cfg(policy_dir, tmp_path, max_steps=60, episodes_per_task=1, execute_steps=4, videos_per_task=0))
    task = res["tasks"]["PushCube-v1"]
    assert task["max_steps"] == 60 and res["max_steps"] == {"PushCube-v1": 60}
    assert [r["length"] for r in task["runs"]] == [60] and not task["runs"][0]["success"]
    saved = json.loads((tmp_path / "evaluate" / "default" / "results.json").read_text())
    assert saved["tasks"]["PushCube-v1"]["max_steps"] == 60


def test_the_default_limit_is_the_imitation_limit_not_the_registered_one():
    from fvla_rl.collectors.evaluation import PolicyEvaluator
    from fvla_rl.envs.maniskill import imitation_limit, registered_limit

    assert (
        registered_limit("PushCube") == 50
        and imitation_limit("PushCube") == 100
        and imitation_limit("PickCube-v1") == 100
    )
    assert imitation_limit("StackCube") == 2 * registered_limit("StackCube")
    ev = PolicyEvaluator({"PushCube-v1": [1], "PickCube-v1": [1]}, resolution=32, workers=0, execute_steps=8)
    assert ev.limits == {"PushCube-v1": 100, "PickCube-v1": 100}
    assert PolicyEvaluator({"PushCube-v1": [1]}, 32, 0, 8, max_steps=70).limits == {"PushCube-v1": 70}


@pytest.mark.slow
def test_the_demonstrator_row_is_the_motion_planner_on_the_same_seeds_and_limit(tmp_path):
    """policy=demonstrator: the planner's demo of each seed, re-executed in the policies' control mode, succeeds when
    it reaches success within the limit; at a limit shorter than any PushCube demo (> 50 steps) it cannot."""
    full = evaluate(cfg("demonstrator", tmp_path / "a", max_steps=100, episodes_per_task=1, videos_per_task=0))
    run = full["tasks"]["PushCube-v1"]["runs"][0]
    assert full["policy"] == "demonstrator" and run["success"] and 40 < run["length"] <= 100
    cut = evaluate(cfg("demonstrator", tmp_path / "b", max_steps=30, episodes_per_task=1, videos_per_task=0))
    assert cut["tasks"]["PushCube-v1"]["runs"][0] == {"seed": 100000, "success": False, "length": 30, "ret": None}
    with pytest.raises(ValueError, match="motion-planning solution"):
        evaluate(cfg("demonstrator", tmp_path / "c", tasks=["RollBall"]))


class _NoWorkers:
    """Stands in for WorkerPool: records the workers' env settings and plays unsuccessful 3-step episodes."""

    built: list = []

    def __init__(self, num_workers, worker_kwargs, ray_address=None):
        type(self).built.append(worker_kwargs)

    def run(self, jobs, method):
        from fvla_rl.collectors.workers import EpisodeResult

        for task, seed, *_ in jobs:
            yield EpisodeResult(task, seed, 0, None, True, dict(success=False, length=3, ret=0.0), 0.0)

    def shutdown(self):
        pass


def _store(tmp_path, make_episode, render, name="store"):
    store = EpisodeStore.create(
        tmp_path / name, StoreMeta(resolution=32, control_mode="pd_ee_delta_pose", max_frames=100)
    )
    store.meta.render = render
    store.append_episode(make_episode(10, resolution=32), task="PushCube-v1", seed=0)
    store.close()
    return str(tmp_path / name)


@pytest.fixture
def no_workers(monkeypatch):
    import fvla_rl.collectors.pool as pool

    monkeypatch.setattr(_NoWorkers, "built", [])
    monkeypatch.setattr(pool, "WorkerPool", _NoWorkers)
    return _NoWorkers


def test_a_store_rendered_on_a_gpu_is_refused_without_cuda_before_any_worker_starts(
    policy_dir, tmp_path, make_episode, monkeypatch, no_workers
):
    import fvla_rl.envs.maniskill as ms
    from fvla_rl.collectors.evaluation import RenderMismatchError

    monkeypatch.setattr(ms, "software_rendering", lambda: True)  # this machine: no CUDA
    store = _store(tmp_path, make_episode, {"lite_wrist_camera": False, "render_backend": "sapien_cuda"})
    with pytest.raises(
        RenderMismatchError, match="render_backend=sapien_cuda .*renders with sapien_cpu.*allow_render_mismatch=true"
    ):
        evaluate(cfg(policy_dir, tmp_path / "runs", store=store))
    assert no_workers.built == [] and not (tmp_path / "runs").exists()

    res = evaluate(cfg(policy_dir, tmp_path / "runs", store=store, allow_render_mismatch=True))  # on purpose
    assert no_workers.built[-1]["render_backend"] == "sapien_cpu" and no_workers.built[-1]["lite_wrist_camera"] is False
    assert res["render"] == {"lite_wrist_camera": False, "render_backend": "sapien_cpu"}


def test_the_workers_render_as_the_store_records(policy_dir, tmp_path, make_episode, no_workers):
    """Whatever this machine's default: a CPU-rendered store without the lite camera is evaluated that way."""
    recorded = {"lite_wrist_camera": False, "render_backend": "sapien_cpu"}
    res = evaluate(cfg(policy_dir, tmp_path / "runs", store=_store(tmp_path, make_episode, recorded)))
    assert {k: no_workers.built[-1][k] for k in recorded} == recorded and res["render"] == recorded
    saved = json.loads((tmp_path / "runs" / "evaluate" / "default" / "results.json").read_text())
    assert saved["render"] == recorded
    assert saved["machine"]["cpu_capability"] and saved["machine"]["torch"]  # where it ran (fvla_rl.machine)


def test_a_store_without_render_settings_evaluates_with_this_machines_defaults(
    policy_dir, tmp_path, make_episode, no_workers
):
    from fvla_rl.envs.maniskill import render_settings

    store = _store(tmp_path, make_episode, None)
    meta = json.loads((tmp_path / "store" / "meta.json").read_text())
    del meta["render"]  # as written before stores recorded it
    (tmp_path / "store" / "meta.json").write_text(json.dumps(meta))
    res = evaluate(cfg(policy_dir, tmp_path / "runs", store=store))
    assert res["overall"]["episodes"] == 2 and res["render"] == render_settings()


@pytest.mark.slow
def test_a_real_evaluation_builds_its_envs_with_the_stores_wrist_camera(policy_dir, tmp_path, make_episode):
    """On the simulator (in-process worker): the robot of the eval env is the one the store was rendered with; the
    lite camera is this machine's default without CUDA, so a store recorded without it shows the setting is the
    store's."""
    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    from fvla_rl.envs.maniskill import _stock_urdf, lite_wristcam_urdf

    for lite, urdf in ((False, _stock_urdf()), (True, lite_wristcam_urdf())):
        store = _store(
            tmp_path, make_episode, {"lite_wrist_camera": lite, "render_backend": "sapien_cpu"}, name=f"s{lite}"
        )
        res = evaluate(
            cfg(policy_dir, tmp_path / f"r{lite}", store=store, episodes_per_task=1, max_steps=4, videos_per_task=0)
        )
        assert PandaWristCam.urdf_path == str(urdf) and res["render"]["lite_wrist_camera"] is lite
        assert res["tasks"]["PushCube-v1"]["runs"][0]["length"] == 4

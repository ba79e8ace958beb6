"""Collection on the real simulator with real Ray workers, into a real store on disk."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore
from fvla_rl.stages.collect import CollectConfig, collect, plan_jobs


def _assert_consistent(store: EpisodeStore):
    """Whole episodes only: every committed episode's rows carry its id and consecutive steps."""
    assert store.num_frames == sum(e.length for e in store.meta.episodes)
    for i, rec in enumerate(store.meta.episodes):
        ep = store.episode(i)
        assert ep[keys.EPISODE].unique().tolist() == [rec.id]
        assert torch.equal(ep[keys.STEP], torch.arange(rec.length))
        assert bool(ep[keys.NEXT, keys.DONE][-1]) and not ep[keys.NEXT, keys.DONE][:-1].any()
    seeds = [(e.task, e.seed) for e in store.meta.episodes]
    assert len(seeds) == len(set(seeds)), "duplicate episodes"


def test_unknown_task_fails_before_any_work():
    from fvla_rl.envs.maniskill import UnknownTaskError

    with pytest.raises(UnknownTaskError):
        CollectConfig(tasks=["PickCube", "NotATask"])


@pytest.mark.parametrize(
    "override, message",
    [
        (dict(resolution=0), "resolution=0: it must be a positive multiple of 16"),
        (dict(resolution=40), "resolution=40: it must be a positive multiple of 16"),
        (dict(workers=100), rf"workers=100 but this machine can schedule {len(os.sched_getaffinity(0))} CPUs"),
        (
            dict(tasks=["PickCube", "PickSingleYCB"]),
            r"no demonstration source for PickSingleYCB-v1: .*PickCube-v1.*fvla import-lerobot.*EpisodeWorker.rollout",
        ),
        # empty work once made an empty store and reported success
        (dict(tasks=[]), r"tasks=\[\]: name at least one task.*tasks=\[PickCube\]"),
        (dict(episodes_per_task=0), "episodes_per_task=0: it must be >= 1"),
        (dict(episodes_per_task=-1), "episodes_per_task=-1: it must be >= 1"),
    ],
)
def test_bad_config_is_refused_before_anything_is_created(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        CollectConfig(**{"store": str(tmp_path / "store"), **override})
    assert not (tmp_path / "store").exists()


def test_store_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="is a file, not a store directory"):
        CollectConfig(store=str(tmp_path / "file"))


class _OutOfOrderPool:
    """Stands in for WorkerPool: ``width`` jobs in flight, the newest and the oldest finish in turn; seeds in ``fail``
    produce nothing, seeds in ``short`` a 1-frame successful demo (a scene solved at reset); ``interrupt_after``
    results, then Ctrl-C. ``ran`` lists the jobs run."""

    width, fail, short, interrupt_after = 3, {("PickCube-v1", 1), ("PushCube-v1", 2)}, set(), None
    ran: list = []
    worker_kwargs: dict = {}  # of the last pool built

    def __init__(self, num_workers, worker_kwargs, ray_address=None):
        self.restarts = 0
        type(self).worker_kwargs = worker_kwargs

    def run(self, jobs, method, stop=lambda job: False):
        from fvla_rl.collectors.workers import EpisodeResult
        from tests.conftest import synthetic_episode

        jobs, flight, n = iter(jobs), [], 0
        while True:
            while len(flight) < self.width and (job := next((j for j in jobs if not stop(j)), None)):
                flight.append(job)
            if not flight:
                return
            task, seed = flight.pop(-1 if n % 2 == 0 else 0)
            self.ran.append((task, seed))
            ok = (task, seed) not in self.fail
            length = 1 if (task, seed) in self.short else 5 + seed
            ep = synthetic_episode(length, resolution=16, seed=seed) if ok else None
            yield EpisodeResult(task, seed, 0, ep, ok, dict(length=length, control_freq=20.0), 0.0)
            n += 1
            if n == self.interrupt_after:
                raise KeyboardInterrupt

    def shutdown(self):
        pass


def _content(path):
    s = EpisodeStore.open(path)
    return [(e.id, e.task, e.seed, e.start, e.length) for e in s.meta.episodes], s.meta.failed_seeds


def test_store_content_depends_only_on_the_config_not_on_finishing_order(tmp_path, monkeypatch):
    """Out-of-order finishing, and an interrupted run plus its rerun, give the same store as in-order
    finishing: each task keeps its lowest successful seeds, committed in job order."""
    import fvla_rl.collectors.pool as pool

    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    kw = dict(tasks=["PickCube", "PushCube"], episodes_per_task=3, workers=0, resolution=16, progress=False)
    monkeypatch.setattr(_OutOfOrderPool, "width", 1)
    collect(CollectConfig(store=str(tmp_path / "in_order"), **kw))
    reference = _content(tmp_path / "in_order")
    assert [(t, s) for _, t, s, _, _ in reference[0]] == [
        ("PickCube-v1", 0),
        ("PushCube-v1", 0),
        ("PushCube-v1", 1),
        ("PickCube-v1", 2),
        ("PickCube-v1", 3),
        ("PushCube-v1", 3),
    ]
    assert reference[1] == {"PickCube-v1": [1], "PushCube-v1": [2]}

    monkeypatch.setattr(_OutOfOrderPool, "width", 3)
    collect(CollectConfig(store=str(tmp_path / "out_of_order"), **kw))
    assert _content(tmp_path / "out_of_order") == reference

    monkeypatch.setattr(_OutOfOrderPool, "interrupt_after", 7)
    with pytest.raises(KeyboardInterrupt):
        collect(CollectConfig(store=str(tmp_path / "resumed"), **kw))
    partial = _content(tmp_path / "resumed")[0]
    assert 0 < len(partial) < 6 and partial == reference[0][: len(partial)]
    monkeypatch.setattr(_OutOfOrderPool, "interrupt_after", None)
    collect(CollectConfig(store=str(tmp_path / "resumed"), **kw))
    assert _content(tmp_path / "resumed") == reference


def test_a_demo_solved_at_reset_is_refused_recorded_and_not_retried(tmp_path, monkeypatch):
    """A 1-frame successful demo is not stored: its seed is recorded as refused (apart from failed plans), counted in
    the run's provenance and the summary, replaced by the next seed whatever the finishing order, and skipped by a
    rerun."""
    import fvla_rl.collectors.pool as pool
    from fvla_rl.data.store import format_summary

    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    monkeypatch.setattr(_OutOfOrderPool, "short", {("PickCube-v1", 0), ("PushCube-v1", 1)})
    kw = dict(tasks=["PickCube", "PushCube"], episodes_per_task=2, workers=0, resolution=16, progress=False)
    for width in (1, 3):
        monkeypatch.setattr(_OutOfOrderPool, "width", width)
        collect(CollectConfig(store=str(tmp_path / f"w{width}"), **kw))
    assert _content(tmp_path / "w1") == _content(tmp_path / "w3")
    store = EpisodeStore.open(tmp_path / "w1")
    assert [(e.task, e.seed) for e in store.meta.episodes] == [
        ("PushCube-v1", 0),
        ("PickCube-v1", 2),
        ("PickCube-v1", 3),
        ("PushCube-v1", 3),
    ]
    assert min(e.length for e in store.meta.episodes) >= 5
    assert store.meta.refused_seeds == {"PickCube-v1": [0], "PushCube-v1": [1]}
    assert store.meta.failed_seeds == {"PickCube-v1": [1], "PushCube-v1": [2]}
    run = store.meta.provenance["collect"][-1]
    assert (run["refused"], run["failed"], run["min_demo_steps"]) == (2, 2, 5)
    assert run["machine"]["cpu_capability"]  # the host the store was collected on (fvla_rl.machine)
    assert run["digest"] == store.digest()["all"]  # the content it left
    assert "2 failed (planner or conversion), 2 refused" in format_summary(store.summary())

    monkeypatch.setattr(_OutOfOrderPool, "ran", [])
    monkeypatch.setattr(_OutOfOrderPool, "width", 1)  # one job in flight: no surplus jobs in `ran`
    collect(CollectConfig(store=str(tmp_path / "w1"), **{**kw, "episodes_per_task": 3}))
    assert _OutOfOrderPool.ran == [("PickCube-v1", 4), ("PushCube-v1", 4)]  # neither refused seed is tried again
    assert EpisodeStore.open(tmp_path / "w1").meta.refused_seeds == {"PickCube-v1": [0], "PushCube-v1": [1]}


def test_the_store_records_the_render_settings_its_workers_were_told_to_use(tmp_path, monkeypatch):
    import fvla_rl.collectors.pool as pool
    from fvla_rl.envs.maniskill import render_settings

    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    kw = dict(tasks=["PushCube"], episodes_per_task=1, workers=0, resolution=16, progress=False)
    collect(CollectConfig(store=str(tmp_path / "default"), **kw))
    here = render_settings()  # this machine's: sapien_cpu and the lite camera without CUDA, sapien_cuda with it
    assert EpisodeStore.open(tmp_path / "default").meta.render == here
    assert {k: _OutOfOrderPool.worker_kwargs[k] for k in here} == here
    collect(CollectConfig(store=str(tmp_path / "full"), lite_wrist_camera=False, **kw))
    assert EpisodeStore.open(tmp_path / "full").meta.render["lite_wrist_camera"] is False
    assert _OutOfOrderPool.worker_kwargs["lite_wrist_camera"] is False


def test_continuing_a_store_renders_as_it_was_rendered_or_is_refused_naming_both(tmp_path, monkeypatch):
    import json

    import fvla_rl.collectors.pool as pool
    import fvla_rl.envs.maniskill as ms
    from fvla_rl.data.store import StoreError

    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    kw = dict(
        tasks=["PushCube"], episodes_per_task=1, workers=0, resolution=16, progress=False, store=str(tmp_path / "s")
    )
    collect(CollectConfig(lite_wrist_camera=False, **kw))
    more = {**kw, "episodes_per_task": 2}
    with pytest.raises(
        StoreError, match="rendered with lite_wrist_camera=False but this command asks for lite_wrist_camera=True"
    ):
        collect(CollectConfig(lite_wrist_camera=True, **more))
    collect(CollectConfig(**more))  # unset: the store's setting, whatever this machine's default
    assert _OutOfOrderPool.worker_kwargs["lite_wrist_camera"] is False
    assert len(EpisodeStore.open(tmp_path / "s")) == 2

    meta = tmp_path / "s" / "meta.json"
    m = json.loads(meta.read_text())
    meta.write_text(json.dumps({**m, "render": {"lite_wrist_camera": False, "render_backend": "sapien_cuda"}}))
    monkeypatch.setattr(ms, "software_rendering", lambda: True)  # this machine: no CUDA
    with pytest.raises(
        StoreError, match="rendered on a GPU \\(render_backend=sapien_cuda\\) and this machine has no CUDA"
    ):
        collect(CollectConfig(**{**kw, "episodes_per_task": 3}))
    assert len(EpisodeStore.open(tmp_path / "s")) == 2

    meta.write_text(json.dumps({k: v for k, v in m.items() if k != "render"}))  # a store from before the record
    collect(CollectConfig(**{**kw, "episodes_per_task": 3}))
    s = EpisodeStore.open(tmp_path / "s")
    assert len(s) == 3 and s.meta.render is None  # its older episodes' settings stay unknown, not claimed


def test_settle_steps_reach_the_workers_are_recorded_and_a_rerun_with_others_is_refused(tmp_path, monkeypatch):
    import json

    import fvla_rl.collectors.pool as pool
    from fvla_rl.data.store import StoreError

    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    kw = dict(
        tasks=["PushCube"], episodes_per_task=1, workers=0, resolution=16, progress=False, store=str(tmp_path / "s")
    )
    collect(CollectConfig(settle_steps=16, **kw))
    assert _OutOfOrderPool.worker_kwargs["settle_steps"] == 16
    assert EpisodeStore.open(tmp_path / "s").meta.settle_steps == 16
    with pytest.raises(StoreError, match="recorded with settle_steps=16 and this command asks for settle_steps=0"):
        collect(CollectConfig(**{**kw, "episodes_per_task": 2}))
    assert len(EpisodeStore.open(tmp_path / "s")) == 1  # nothing added
    collect(CollectConfig(settle_steps=16, **{**kw, "episodes_per_task": 2}))
    assert len(EpisodeStore.open(tmp_path / "s")) == 2

    meta = tmp_path / "s" / "meta.json"  # a store from before the record: its demos end at their first success
    meta.write_text(json.dumps({k: v for k, v in json.loads(meta.read_text()).items() if k != "settle_steps"}))
    with pytest.raises(StoreError, match="recorded with settle_steps=0"):
        collect(CollectConfig(settle_steps=16, **{**kw, "episodes_per_task": 3}))
    with pytest.raises(ValueError, match="settle_steps=-1: it must be >= 0"):
        CollectConfig(settle_steps=-1, **kw)


def test_a_store_of_the_older_proprio_layout_is_refused_before_any_demo_and_a_new_one_records_its_fields(
    tmp_path, monkeypatch, make_episode
):
    """Stores collected before the task goal was appended hold 18-d proprio: continuing one would fail at the first
    commit, so collect refuses it upfront naming both widths; a new store records what each entry is."""
    import fvla_rl.collectors.pool as pool
    from fvla_rl.data.store import StoreError, StoreMeta
    from fvla_rl.envs.maniskill import PROPRIO_FIELDS

    old = EpisodeStore.create(tmp_path / "old", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
    ep = make_episode(5)
    ep.set(keys.PROPRIO, ep[keys.PROPRIO][:, :18].clone())
    old.append_episode(ep, task="PushCube-v1", seed=0)
    old.close()
    monkeypatch.setattr(pool, "WorkerPool", _OutOfOrderPool)
    kw = dict(tasks=["PushCube"], episodes_per_task=2, workers=0, resolution=16, progress=False)
    with pytest.raises(StoreError, match="holds 18-d proprio and this collector records 21-d"):
        collect(CollectConfig(store=str(tmp_path / "old"), **kw))
    assert len(EpisodeStore.open(tmp_path / "old")) == 1
    collect(CollectConfig(store=str(tmp_path / "new"), **kw))
    assert EpisodeStore.open(tmp_path / "new").meta.proprio_fields == PROPRIO_FIELDS


def test_a_first_ctrl_c_is_raised_between_commits_a_second_at_once_and_the_handler_is_restored():
    from fvla_rl.stages.collect import DeferredInterrupt

    before = signal.getsignal(signal.SIGINT)
    with DeferredInterrupt() as interrupt:
        interrupt.check()  # nothing asked yet
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert interrupt.requested
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is before


def test_seeds_are_planned_per_task_and_skip_stored_and_failed(tmp_path, make_episode):
    from fvla_rl.data.store import StoreMeta

    store = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
    store.append_episode(make_episode(5), task="PickCube-v1", seed=10)
    store.mark_failed("PickCube-v1", 11)
    cfg = CollectConfig(tasks=["PickCube", "PushCube"], episodes_per_task=2, seed=10, store=str(tmp_path / "s"))
    jobs, need = plan_jobs(store, cfg)
    assert need == {"PickCube-v1": 1, "PushCube-v1": 2}
    first = [next(jobs) for _ in range(4)]
    assert first == [("PushCube-v1", 10), ("PushCube-v1", 11), ("PickCube-v1", 12), ("PushCube-v1", 12)]


@pytest.mark.slow
def test_demos_of_two_tasks_with_two_ray_workers_end_to_end(tmp_path):
    cfg = CollectConfig(
        tasks=["PickCube", "PushCube"],
        episodes_per_task=1,
        workers=2,
        resolution=32,
        store=str(tmp_path / "store"),
        progress=False,
    )
    collect(cfg)
    store = EpisodeStore.open(tmp_path / "store")
    assert sorted(e.task for e in store.meta.episodes) == ["PickCube-v1", "PushCube-v1"]
    assert {e.worker for e in store.meta.episodes} <= {0, 1}
    assert all(e.success for e in store.meta.episodes)
    _assert_consistent(store)
    ep = store.episode(0)
    assert ep[keys.PIXELS].shape[1:] == (2, 3, 32, 32) and ep[keys.PIXELS].float().std() > 5
    assert store.meta.provenance["collect"][0]["workers"] == 2
    assert store.meta.control_freq == 20.0  # ManiSkill's control_freq of the tabletop tasks
    from fvla_rl.envs.maniskill import render_settings

    assert store.meta.render == render_settings()  # what the Ray workers rendered with (make_gym_env checks it)
    # a second run of the same config does nothing: the store already has what was asked
    collect(cfg)
    assert len(EpisodeStore.open(tmp_path / "store")) == 2


def _wait_for(pred, timeout, what):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def _episodes(path):
    try:
        return len(EpisodeStore.open(path))
    except Exception:  # noqa: BLE001 (not created yet)
        return 0


def _ray_worker_pids(driver_pid):
    """EpisodeWorker actor processes descending from ``driver_pid`` (its private Ray), not others'."""
    out = subprocess.run(["ps", "-eo", "pid=,ppid=,args="], capture_output=True, text=True).stdout
    rows = [line.split(None, 2) for line in out.splitlines() if line.strip()]
    parent = {int(r[0]): int(r[1]) for r in rows}

    def descends(pid):
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == driver_pid:
                return True
        return False

    return [int(r[0]) for r in rows if len(r) == 3 and "ray::EpisodeWorker" in r[2] and descends(int(r[0]))]


def _run_collect(store_path, episodes, log_file, tmp_path, during):
    """``fvla collect`` of PickCube in a subprocess with 2 Ray workers; ``during(proc)`` acts on it while it runs."""
    args = [
        sys.executable,
        "-m",
        "fvla_rl.stages.collect",
        "tasks=[PickCube]",
        f"episodes_per_task={episodes}",
        "workers=2",
        "resolution=32",
        f"store={store_path}",
        "progress=false",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    with open(log_file, "w") as log:
        # unbuffered: Hydra logs to stdout, which a file makes block-buffered; a log line must reach the file when
        # it is logged, not when the run ends
        proc = subprocess.Popen(
            args, stdout=log, stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}
        )
        try:
            during(proc)
            proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
    return proc.returncode, log_file.read_text()


@pytest.mark.slow
def test_killed_worker_and_ctrl_c_leave_whole_episodes_and_resume(tmp_path):
    """SIGKILL a Ray worker mid-run: it is replaced, its episode redone, the run completes. Then Ctrl-C a run that
    continues the store: it holds whole episodes only, and rerunning continues to the requested count.

    Two runs, because one raced: episodes are committed in seed order, so the killed worker's episode holds back
    every later one until it is redone, and the surviving worker could finish all the rest meanwhile; a Ctrl-C
    after the kill then came after the last commit (seen in CI at 4, 8 and 24 episodes)."""
    store_path = tmp_path / "store"

    def kill_a_worker(proc):
        _wait_for(lambda: _episodes(store_path) >= 1, 300, "the first episode")
        pids = _ray_worker_pids(proc.pid)
        assert pids, "no Ray worker process of this driver found"
        os.kill(pids[0], signal.SIGKILL)

    code, out = _run_collect(store_path, 12, tmp_path / "kill.log", tmp_path, kill_a_worker)
    assert code == 0 and "died" in out and "replacing" in out, out[-2000:]
    store = EpisodeStore.open(store_path)
    _assert_consistent(store)
    assert len(store) == 12 and [e.seed for e in store.meta.episodes] == sorted(e.seed for e in store.meta.episodes)

    def interrupt(proc):  # two commits into 88 more episodes: far more work left than a Ctrl-C takes to land
        _wait_for(lambda: _episodes(store_path) >= 14, 300, "two episodes of the continued run")
        proc.send_signal(signal.SIGINT)

    code, out = _run_collect(store_path, 100, tmp_path / "ctrl_c.log", tmp_path, interrupt)
    assert code == 130 and "interrupted" in out, out[-2000:]
    store = EpisodeStore.open(store_path)
    _assert_consistent(store)
    n_before = len(store)
    seeds_before = [e.seed for e in store.meta.episodes]
    assert 14 <= n_before < 100
    # resume: continued (in-process worker this time; two more episodes), no duplicates
    collect(
        CollectConfig(
            tasks=["PickCube"],
            episodes_per_task=n_before + 2,
            workers=0,
            resolution=32,
            store=str(store_path),
            progress=False,
        )
    )
    store = EpisodeStore.open(store_path)
    assert len(store) == n_before + 2
    _assert_consistent(store)
    assert [e.seed for e in store.meta.episodes[:n_before]] == seeds_before  # kept, and continued after

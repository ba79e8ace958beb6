"""The `rl` stage: PPO on real ManiSkill with 2 Ray workers, weights pushed every iteration, resume, and the
errors a user can make (a model directory without a student head, an unknown task, GPU envs on the CPU)."""

import json

import pytest
import torch

from fvla_rl.models.checkpoint import CheckpointError, save_model
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.stages.rl import RLConfig, rl
from tests.models.conftest import tiny_student
from tests.models.test_policy import env_units


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("policy") / "model"
    norm, *_ = env_units()
    FutureVLAPolicy(tiny_student("flow").eval(), norm).save(d)
    return d


def cfg(policy_dir, run_root, **kw):
    base = dict(
        policy=str(policy_dir),
        store=None,
        task="PushCube",
        resolution=32,
        max_steps=12,
        execute_steps=4,
        iterations=3,
        workers=2,
        frames_per_batch=8,
        epochs=2,
        minibatch_size=8,
        lr=0.02,
        critic_warmup=1,
        eval_episodes=0,
        checkpoint_every=1,
        run_root=str(run_root),
        logger="csv",
        progress=False,
    )
    return RLConfig(**{**base, **kw})


def rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_a_model_directory_without_a_student_head_is_refused_with_what_to_train(policy_dir, tmp_path):
    jvpm = tmp_path / "pretrain_model"
    save_model(jvpm, "jvpm", {}, torch.nn.Linear(2, 2))  # a pretrain model: no student, nothing RL can act with
    with pytest.raises(CheckpointError, match="holds a 'jvpm' model.*fvla align"):
        rl(cfg(jvpm, tmp_path))
    with pytest.raises(CheckpointError, match="no fvla_rl model"):
        rl(cfg(tmp_path / "nowhere", tmp_path))
    assert not (tmp_path / "rl").exists()  # refused before a run directory or a worker


def test_an_unknown_task_and_impossible_settings_are_refused_before_anything_starts(policy_dir, tmp_path):
    from fvla_rl.envs.maniskill import UnknownTaskError

    with pytest.raises(UnknownTaskError, match="PushBall"):
        rl(cfg(policy_dir, tmp_path, task="PushBall"))
    with pytest.raises(ValueError, match="multiple of the workers"):
        cfg(policy_dir, tmp_path, frames_per_batch=7)
    with pytest.raises(ValueError, match="reward must be"):
        cfg(policy_dir, tmp_path, reward="shaped")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs CUDA"):
            rl(cfg(policy_dir, tmp_path, num_envs=4, frames_per_batch=8))
    assert not (tmp_path / "rl").exists()


def test_the_chunk_envs_render_as_the_store_records_and_a_gpu_rendered_store_is_refused_without_cuda(
    policy_dir, tmp_path, make_episode, monkeypatch
):
    import fvla_rl.collectors.pool as pool
    import fvla_rl.collectors.rollouts as rollouts
    import fvla_rl.envs.maniskill as ms
    from fvla_rl.collectors.evaluation import RenderMismatchError
    from fvla_rl.data.store import EpisodeStore, StoreMeta

    def store_rendered(name, render):
        s = EpisodeStore.create(
            tmp_path / name, StoreMeta(resolution=32, control_mode="pd_ee_delta_pose", max_frames=50)
        )
        s.meta.render = render
        s.append_episode(make_episode(5, resolution=32), task="PushCube-v1", seed=0)
        s.close()
        return str(tmp_path / name)

    class Built(Exception):
        pass

    def collector(env_fns, **kw):  # stop where the workers would start: the env factories say how they render
        raise Built(env_fns)

    monkeypatch.setattr(pool, "init_ray", lambda **kw: None)
    monkeypatch.setattr(rollouts, "make_ray_collector", collector)
    cpu = {"lite_wrist_camera": False, "render_backend": "sapien_cpu"}
    with pytest.raises(Built) as built:
        rl(cfg(policy_dir, tmp_path / "runs", store=store_rendered("cpu", cpu)))
    assert all({k: fn.keywords[k] for k in cpu} == cpu for fn in built.value.args[0])

    monkeypatch.setattr(ms, "software_rendering", lambda: True)  # this machine: no CUDA
    gpu = store_rendered("gpu", {"lite_wrist_camera": False, "render_backend": "sapien_cuda"})
    with pytest.raises(RenderMismatchError, match="sapien_cuda.*sapien_cpu.*allow_render_mismatch=true"):
        rl(cfg(policy_dir, tmp_path / "refused", store=gpu))
    assert not (tmp_path / "refused").exists()  # before a run directory or a worker


def test_per_head_defaults_fill_the_fields_left_null_and_a_given_value_wins(policy_dir, tmp_path):
    from fvla_rl.stages.rl import HEAD_DEFAULTS, head_settings, load_actor, policy_head

    assert policy_head(policy_dir) == "flow"
    unset = cfg(policy_dir, tmp_path, lr=None)
    assert head_settings(unset, "flow") == HEAD_DEFAULTS["flow"] and head_settings(unset, "oft") == HEAD_DEFAULTS["oft"]
    assert (
        HEAD_DEFAULTS["flow"].clip_epsilon < HEAD_DEFAULTS["oft"].clip_epsilon
    )  # the chain's ratio is clipped tighter
    given = head_settings(cfg(policy_dir, tmp_path, lr=0.02, clip_epsilon=0.3, init_std=0.2), "flow")
    assert (given.lr, given.clip_epsilon, given.init_std) == (0.02, 0.3, 0.2)
    actor = load_actor(unset, "PushCube-v1")  # the actor starts at the head's noise scale
    assert actor.stochastic.noise_scale() == pytest.approx(HEAD_DEFAULTS["flow"].init_std, rel=1e-5)
    with pytest.raises(ValueError, match="sigma_lr"):
        cfg(policy_dir, tmp_path, sigma_lr=0.0)


def test_the_noise_scale_has_its_own_optimizer_group_and_moves_after_one_update(policy_dir, tmp_path):
    from fvla_rl import keys
    from fvla_rl.objectives.ppo import ChunkPPOLoss
    from fvla_rl.runs.train import train_step
    from fvla_rl.stages.rl import load_actor, make_optimizer
    from tests.models.test_stochastic import observation

    run = cfg(
        policy_dir, tmp_path, lr=1e-12, sigma_lr=1e-2, critic_lr=1e-3, weight_decay=0.1
    )  # the student barely moves
    actor = load_actor(run, "PushCube-v1")
    opt, clip = make_optimizer(actor, run, head_settings_of(run))
    groups = {g["name"]: g for g in opt.param_groups}
    assert {n: g["lr"] for n, g in groups.items()} == {"actor": 1e-12, "sigma": 1e-2, "critic": 1e-3}
    assert groups["sigma"]["weight_decay"] == 0.0 and groups["sigma"]["params"] == [actor.stochastic.log_sigma]
    owned = [id(p) for g in opt.param_groups for p in g["params"]]
    assert len(owned) == len(set(owned)) == len(list(actor.parameters()))  # every parameter in exactly one group
    assert set(clip) == {"actor", "critic"} and any(p is actor.stochastic.log_sigma for p in clip["actor"])
    actor.generator = torch.Generator().manual_seed(0)
    td = actor(observation(4))
    td.set(keys.ADVANTAGE, torch.tensor([[1.0], [-1.0], [0.5], [-0.5]]))
    td.set(keys.VALUE_TARGET, torch.ones(4, 1))
    cond, valid, proprio, feats, mask = actor.features(td[keys.PIXELS], td[keys.INSTRUCTION].tolist())
    td.set(keys.VLM_OUTPUT, feats)
    td.set(keys.VLM_MASK, mask)
    sigma, student = actor.stochastic.log_sigma.detach().clone(), actor.student.head.out[-1].weight.detach().clone()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    _, _, norms = train_step(ChunkPPOLoss(actor, clip_epsilon=0.2), [td], opt, sched, clip, 1.0, 1, None)
    assert set(norms) == {"actor", "critic"} and all(float(v) > 0 for v in norms.values())
    # Adam's first step moves every parameter by about its group's lr: sigma by ~1e-2, the student by ~1e-12
    assert (actor.stochastic.log_sigma.detach() - sigma).abs().min() > 1e-3
    assert (actor.student.head.out[-1].weight.detach() - student).abs().max() < 1e-9


def head_settings_of(run):
    from fvla_rl.stages.rl import head_settings, policy_head

    return head_settings(run, policy_head(run.policy))


def test_seeded_workers_draw_the_same_noise_in_a_repeated_run_and_different_noise_per_worker_and_resume(
    policy_dir, tmp_path
):
    from fvla_rl import keys
    from fvla_rl.stages.rl import noise_seed, worker_actor
    from tests.models.test_stochastic import observation

    def first_actions(worker, iteration, seed=0):
        actor = worker_actor(cfg(policy_dir, tmp_path, seed=seed), "PushCube-v1", worker, iteration)
        return actor(observation(2))[keys.ACTION_SAMPLE]

    same = first_actions(0, 0)
    torch.testing.assert_close(first_actions(0, 0), same, atol=0, rtol=0)  # the seeded run repeated
    for other in (first_actions(1, 0), first_actions(0, 5), first_actions(0, 0, seed=1)):  # worker, resume point, seed
        assert not torch.allclose(other, same)
    assert len({noise_seed(s, w, i) for s in range(3) for w in range(4) for i in range(3)}) == 36


def test_training_and_both_evaluations_share_one_episode_limit_and_each_worker_gets_its_own_noise_seed(
    policy_dir, tmp_path, monkeypatch
):
    import fvla_rl.collectors.evaluation as evaluation
    import fvla_rl.collectors.pool as pool
    import fvla_rl.collectors.rollouts as rollouts
    from fvla_rl.envs.maniskill import imitation_limit

    class Built(Exception):
        pass

    evaluators = []

    class Evaluator(evaluation.PolicyEvaluator):  # the real limits, no workers
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            evaluators.append(self)

        def __call__(self, policy_dir, **kw):
            return {
                "overall": {"success_rate": 0.0, "mean_length": 1.0, "ci95": [0.0, 1.0]},
                "tasks": {},
                "seconds": 0.0,
            }

        def close(self):
            pass

    def collector(env_fns, **kw):  # stop where the workers would start
        raise Built(env_fns, kw["policy_factory"])

    monkeypatch.setattr(pool, "init_ray", lambda **kw: None)
    monkeypatch.setattr(evaluation, "PolicyEvaluator", Evaluator)
    monkeypatch.setattr(rollouts, "make_ray_collector", collector)
    for max_steps, expected in ((12, 12), (None, imitation_limit("PushCube-v1"))):
        evaluators.clear()
        with pytest.raises(Built) as built:
            rl(cfg(policy_dir, tmp_path / f"runs_{max_steps}", max_steps=max_steps, eval_episodes=1, workers=2))
        env_fns, factories = built.value.args
        assert [fn.keywords["max_episode_steps"] for fn in env_fns] == [expected, expected]
        assert [e.limits for e in evaluators] == [{"PushCube-v1": expected}]  # the evaluation before
        assert [f.args[2:] for f in factories] == [(0, 0), (1, 0)]  # (worker, iteration the run started at)


def test_the_learner_state_checkpoints_its_counters_in_the_layout_every_run_wrote_and_resumes_them(
    policy_dir, tmp_path
):
    from fvla_rl.runs.checkpoint import load_checkpoint
    from fvla_rl.stages.rl import load_actor, make_state

    run = cfg(policy_dir, tmp_path)
    settings = head_settings_of(run)
    state = make_state(run, load_actor(run, "PushCube-v1"), settings, torch.device("cpu"))
    state.policy_version, state.stale_batches, state.env_frames, state.episodes = 3, 1, 40, 2
    state.save(tmp_path / "checkpoints", 2)
    assert state.last_checkpoint == 2
    ckpt = load_checkpoint(tmp_path / "checkpoints")
    # extra["rl"] keeps the keys the stage has written since its first version, so older run directories resume
    assert ckpt.state["extra"]["rl"] == {"policy_version": 3, "stale_batches": 1, "env_frames": 40, "episodes": 2}
    assert set(ckpt.state["generators"]) == {"minibatch"} and (ckpt.path / "actor").is_dir()
    fresh = make_state(run, load_actor(run, "PushCube-v1"), settings, torch.device("cpu"))
    fresh.resume(tmp_path / "checkpoints", 2)
    assert fresh.counters() == state.counters()
    assert (fresh.resumed_version, fresh.last_checkpoint) == (3, 2)  # the fresh workers' versions are shifted by 3
    fresh.resume(tmp_path / "nothing", 0)  # a fresh run: the counters stay, nothing is read
    assert fresh.last_checkpoint is None


@pytest.mark.slow
def test_ppo_with_two_ray_workers_pushes_weights_every_iteration_and_recomputes_the_workers_log_probs(
    policy_dir, tmp_path
):
    res = rl(cfg(policy_dir, tmp_path, eval_episodes=1, eval_workers=0))
    it = [r for r in rows(res.run_dir) if "rl/policy_version" in r]
    assert [r["step"] for r in it] == [1, 2, 3]
    for r in it:  # version 1 is the first push; every batch was collected with the weights pushed just before it
        assert r["rl/batch_policy_version"] == r["step"] and r["rl/policy_version"] == r["step"] + 1
        assert r["rl/stale_batches"] == 0
        # the learner recomputes the log-probs the workers recorded: the same policy, weights included
        assert r["rl/logprob_gap"] < 1e-3
        assert all(v == v and abs(v) != float("inf") for k, v in r.items() if k.startswith("train/"))
        assert r["time/env_frames_per_s"] > 0 and r["time/collect_s"] > 0
    assert it[0]["rl/actor_updates"] == 0 and "train/loss_objective" not in it[0]  # the critic warm-up
    assert it[1]["rl/actor_updates"] == 1 and "train/clip_fraction" in it[1]
    # the actor moved a lot within each iteration (the second epoch's ratios left 1), yet every next batch's recorded
    # log-probs matched the learner's: the workers acted with the weights pushed after the update
    assert it[1]["train/kl_approx"] > 1e-2 and it[2]["train/kl_approx"] > 1e-2
    # each macro-step ran k = 4 env steps (or ended its 12-step episode): 8 chunks -> at most 32 env steps per batch
    assert all(r["time/env_frames"] <= 32 * r["step"] for r in it)
    eval_rows = [r for r in rows(res.run_dir) if "eval/success_rate" in r]
    assert [r["step"] for r in eval_rows] == [0, 3]  # before and after
    assert res.before["overall"]["episodes"] == 1 and res.after["overall"]["episodes"] == 1
    moved = FutureVLAPolicy.from_pretrained(res.model_dir).model.state_dict()
    initial = FutureVLAPolicy.from_pretrained(policy_dir).model.state_dict()
    assert any(not torch.equal(moved[k], initial[k]) for k in initial)  # model/ is the fine-tuned student


@pytest.mark.slow
def test_a_resumed_run_continues_from_its_checkpoint_with_the_learner_state_it_saved(policy_dir, tmp_path):
    from fvla_rl.models.checkpoint import load_weights
    from fvla_rl.runs.checkpoint import load_checkpoint
    from fvla_rl.stages.rl import _ActorCheckpoint, load_actor

    first = rl(cfg(policy_dir, tmp_path, iterations=2))
    ckpt = load_checkpoint(first.run_dir / "checkpoints")
    assert ckpt.step == 2 and ckpt.state["extra"]["rl"]["policy_version"] == 3
    saved = _ActorCheckpoint(load_actor(cfg(policy_dir, tmp_path), "PushCube-v1"))
    load_weights(saved, ckpt.model_dir("actor"))
    second = rl(cfg(policy_dir, tmp_path, iterations=3))
    it = [r for r in rows(second.run_dir) if "rl/policy_version" in r]
    assert [r["step"] for r in it] == [1, 2, 3]
    # the fresh workers got the checkpoint's weights (their versions restart at 0 and are shifted)
    assert it[2]["rl/batch_policy_version"] == 4 and it[2]["rl/stale_batches"] == 0 and it[2]["rl/logprob_gap"] < 1e-3
    assert it[2]["time/env_frames"] > it[1]["time/env_frames"]  # counters went on from the checkpoint's


@pytest.mark.gpu
def test_batched_gpu_envs_replace_the_ray_workers_on_cuda(policy_dir, tmp_path):
    res = rl(cfg(policy_dir, tmp_path, num_envs=4, frames_per_batch=16, iterations=2, device="cuda"))
    it = [r for r in rows(res.run_dir) if "rl/policy_version" in r]
    assert [r["step"] for r in it] == [1, 2] and all(r["rl/stale_batches"] == 0 for r in it)
    assert all(r["rl/logprob_gap"] < 1e-2 for r in it)  # bf16-free fp32 on the GPU: same policy on both sides

import pytest
import torch

from fvla_rl import keys
from fvla_rl.models.normalizer import Normalizer
from fvla_rl.models.policy import FutureVLAPolicy
from tests.models.conftest import current_pixels, student_batch, tiny_student


def constant_student(value: float = 0.0):
    """An OFT student whose head outputs ``value`` at every step (normalised units)."""
    student = tiny_student("oft").eval()
    with torch.no_grad():
        lin = student.head.out[-1]
        lin.weight.zero_()
        lin.bias.fill_(value)
    return student


def env_units():
    mean, std = [0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0], [0.5, 0.5, 0.5, 0.1, 0.1, 0.1, 1.0]
    return Normalizer.from_stats("mean_std", {"mean": mean, "std": std}), torch.tensor(mean), torch.tensor(std)


def test_policy_emits_the_chunk_in_the_envs_units_under_the_vla_schema_key():
    norm, mean, std = env_units()
    policy = FutureVLAPolicy(constant_student(0.5), norm, execute_steps=3)
    assert policy.out_keys == [("vla_action", "chunk")] and keys.PIXELS in policy.in_keys
    out = policy(student_batch().select(keys.PIXELS, keys.INSTRUCTION))
    chunk = out["vla_action", "chunk"]
    assert chunk.shape == (2, 3, 7)
    torch.testing.assert_close(chunk, (mean + 0.5 * std).expand(2, 3, 7))


def test_policy_accepts_an_unbatched_env_observation():
    from tensordict import TensorDict

    norm, mean, _ = env_units()
    td = TensorDict({keys.PIXELS: current_pixels(1)[0]}, batch_size=[])
    td.set_non_tensor(keys.INSTRUCTION, "pick up the cube")
    chunk = FutureVLAPolicy(constant_student(0.0), norm)(td)["vla_action", "chunk"]
    torch.testing.assert_close(chunk, mean.expand(4, 7))


def test_execute_steps_must_fit_in_the_chunk():
    norm, *_ = env_units()
    with pytest.raises(ValueError, match="1..4"):
        FutureVLAPolicy(constant_student(), norm, execute_steps=5)


@pytest.mark.slow
def test_multi_action_executes_k_policy_steps_as_one_macro_step_on_maniskill():
    from torchrl.envs.transforms import MultiAction

    from fvla_rl.envs.maniskill import make_env

    norm, mean, std = env_units()
    policy = FutureVLAPolicy(constant_student(0.0), norm, execute_steps=3)
    env = make_env("PushCube", resolution=64)
    env.append_transform(MultiAction.from_vla(reward_aggregation="sum"))
    elapsed = lambda: int(
        torch.as_tensor(env.base_env._env.unwrapped.elapsed_steps).reshape(-1)[0]
    )  # ManiSkill's counter
    try:
        td = env.reset(seed=0)
        before = elapsed()
        td = env.step(policy(td))
        after = elapsed()
        assert after - before == 3
        assert td["next", keys.PIXELS].shape == (2, 3, 64, 64) and td["next", keys.REWARD].shape == (1,)
    finally:
        env.close()


def test_a_saved_policy_acts_with_its_own_statistics_after_loading(tmp_path):
    norm, mean, std = env_units()
    policy = FutureVLAPolicy(constant_student(0.25), norm, execute_steps=2)
    policy.save(tmp_path / "student")
    again = FutureVLAPolicy.from_pretrained(tmp_path / "student", execute_steps=2)
    td = student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    torch.testing.assert_close(again(td.clone())["vla_action", "chunk"], (mean + 0.25 * std).expand(2, 2, 7))


def test_a_student_directory_without_statistics_is_refused(tmp_path):
    from fvla_rl.models.checkpoint import CheckpointError

    constant_student().save_pretrained(tmp_path / "bare")
    with pytest.raises(CheckpointError, match="normaliser statistics"):
        FutureVLAPolicy.from_pretrained(tmp_path / "bare")


def test_a_mixture_policy_acts_with_the_statistics_of_the_store_holding_the_task(tmp_path):
    from fvla_rl.models.normalizer import StoreNormalizers

    norm_a, mean_a, _ = env_units()
    norm_b = Normalizer.from_stats("mean_std", {"mean": [5.0] * 7, "std": [2.0] * 7})
    norms = StoreNormalizers([norm_a, norm_b], ["ms", "lerobot"], [0.7, 0.3], [["PushCube-v1"], ["pick_up_the_cube"]])
    FutureVLAPolicy(constant_student(0.5), norms).save(tmp_path / "model")  # align saves it without a task
    obs = student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    chunk_b = FutureVLAPolicy.from_pretrained(tmp_path / "model", task="pick_up_the_cube")(obs.clone())[
        "vla_action", "chunk"
    ]
    torch.testing.assert_close(chunk_b, torch.full((2, 4, 7), 5.0 + 0.5 * 2.0))
    chunk_a = FutureVLAPolicy.from_pretrained(tmp_path / "model", task="PushCube-v1")(obs.clone())[
        "vla_action", "chunk"
    ]
    torch.testing.assert_close(
        chunk_a, (mean_a + 0.5 * torch.tensor([0.5, 0.5, 0.5, 0.1, 0.1, 0.1, 1.0])).expand(2, 4, 7)
    )
    with pytest.raises(ValueError, match="task="):
        FutureVLAPolicy.from_pretrained(tmp_path / "model")(obs.clone())
    with pytest.raises(ValueError, match="in none of the stores"):
        FutureVLAPolicy.from_pretrained(tmp_path / "model", task="StackCube-v1")
    forced = FutureVLAPolicy.from_pretrained(tmp_path / "model", task="StackCube-v1", normalizer_store="lerobot")
    torch.testing.assert_close(forced(obs.clone())["vla_action", "chunk"], chunk_b)


def test_an_unbatched_observation_prompts_the_backbone_with_the_instruction_text():
    # ManiSkill's CPU envs give the instruction as NonTensorData, whose str() is its repr, not the text
    from tensordict import TensorDict

    norm, *_ = env_units()
    policy = FutureVLAPolicy(tiny_student("oft").eval(), norm)
    single = TensorDict({keys.PIXELS: current_pixels(1)[0]}, batch_size=[])
    single.set_non_tensor(keys.INSTRUCTION, "push it")
    batched = TensorDict({keys.PIXELS: current_pixels(1)}, batch_size=[1])
    batched[keys.INSTRUCTION] = ["push it"]
    other = batched.clone()
    other[keys.INSTRUCTION] = ["pick up the cube"]
    chunk = policy(single)["vla_action", "chunk"]
    torch.testing.assert_close(chunk, policy(batched)["vla_action", "chunk"][0], atol=1e-5, rtol=0)
    assert not torch.allclose(chunk, policy(other)["vla_action", "chunk"][0], atol=1e-3)  # the text matters


def test_a_policy_reads_the_proprio_prefix_it_was_trained_on_and_refuses_a_shorter_one():
    """The env's proprio only appends (qpos, qvel, then the task goal): a policy from an 18-d store reads the first 18
    of today's 21-d observation; fewer than it reads is an error naming both widths."""
    from tensordict import TensorDict

    from fvla_rl.models.policy import read_observation

    proprio = torch.arange(2 * 21, dtype=torch.float32).reshape(2, 21)
    td = TensorDict({keys.PIXELS: current_pixels(2), keys.PROPRIO: proprio}, batch_size=[2])
    td.set_non_tensor(keys.INSTRUCTION, "pick up the cube")
    _, _, read, _ = read_observation(td, 18)
    assert torch.equal(read, proprio[:, :18])
    assert read_observation(td, 0)[2] is None
    with pytest.raises(ValueError, match="reads 24-d proprio but the observation's 'proprio' has 21"):
        read_observation(td, 24)


def test_temporal_ensembling_averages_every_prediction_of_the_current_step_as_act_weights_them():
    """ACT's rule recomputed by loops: at step t the chunk predicted at step j (t - H < j <= t) holds step t at its
    index t - j, weighted exp(-m (j - j_oldest)); reset() starts a new episode."""
    import math

    identity = Normalizer.from_stats("mean_std", {"mean": [0.0] * 7, "std": [1.0] * 7})
    policy = FutureVLAPolicy(constant_student(), identity, execute_steps=1, temporal_ensemble=0.3)
    horizon = 4  # tiny_student's chunk
    gen = torch.Generator().manual_seed(0)
    chunks = [torch.randn(2, horizon, 7, generator=gen) for _ in range(7)]
    for t, chunk in enumerate(chunks):
        acted = policy._act(chunk)
        assert acted.shape == (2, 1, 7)
        live = [j for j in range(t + 1) if t - j < horizon]
        weights = [math.exp(-0.3 * (j - live[0])) for j in live]
        expected = sum(w * chunks[j][:, t - j] for w, j in zip(weights, live)) / sum(weights)
        torch.testing.assert_close(acted[:, 0], expected)
    policy.reset()
    torch.testing.assert_close(policy._act(chunks[3])[:, 0], chunks[3][:, 0])  # a new episode: its own first step


def test_temporal_ensembling_acts_in_env_units_one_step_at_a_time_and_needs_execute_steps_1():
    norm, mean, std = env_units()
    policy = FutureVLAPolicy(constant_student(0.5), norm, execute_steps=1, temporal_ensemble=0.01)
    obs = student_batch().select(keys.PIXELS, keys.INSTRUCTION)
    for _ in range(3):  # a constant chunk: every mean of its predictions is the constant
        torch.testing.assert_close(policy(obs.clone())["vla_action", "chunk"], (mean + 0.5 * std).expand(2, 1, 7))
    with pytest.raises(ValueError, match="reset"):  # another batch size mid-episode
        policy._act(torch.zeros(3, 4, 7))
    with pytest.raises(ValueError, match="execute_steps=1"):
        FutureVLAPolicy(constant_student(), norm, execute_steps=2, temporal_ensemble=0.01)
    with pytest.raises(ValueError, match="finite"):
        FutureVLAPolicy(constant_student(), norm, execute_steps=1, temporal_ensemble=float("nan"))


def test_evaluate_refuses_temporal_ensembling_without_execute_steps_1():
    from fvla_rl.collectors.evaluation import PolicyEvaluator
    from fvla_rl.stages.evaluate import EvaluateConfig

    with pytest.raises(ValueError, match="execute_steps=1"):
        EvaluateConfig(temporal_ensemble=0.01)
    with pytest.raises(ValueError, match="execute_steps=1"):
        PolicyEvaluator({"PushCube-v1": [0]}, 64, 0, 8, temporal_ensemble=0.01)
    assert EvaluateConfig(temporal_ensemble=0.01, execute_steps=1).temporal_ensemble == 0.01

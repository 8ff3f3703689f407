import copy

import numpy as np
import pytest
import torch as th
from envs import ContinuousCartPole
from stable_baselines3.common.logger import configure

from koi_sb3 import KOIDDPG, KOIRewardWrapper
from koi_sb3.learner.precision import native_bf16, read_cpu_flags, resolve_precision

SMALL = {"learning_starts": 10_000, "batch_size": 64, "buffer_size": 2000, "seed": 0}


def model_with_data(demo, **kwargs):
    """A model whose replay buffer holds finished episodes (no update has run: learning_starts is far)."""
    model = KOIDDPG("MlpPolicy", KOIRewardWrapper(ContinuousCartPole(max_steps=40), [demo]), demos=[demo],
                    **SMALL, **kwargs)
    model.pretrain_bc(steps=50)
    model.learn(400)
    model.set_logger(configure(None, []))
    return model


def test_auto_picks_bf16_only_where_it_is_native(tmp_path):
    assert resolve_precision("auto", "cpu", cpu_flags=frozenset({"avx2", "avx512f"})) == "fp32"
    assert resolve_precision("auto", "cpu", cpu_flags=frozenset({"amx_bf16"})) == "bf16"
    assert resolve_precision("bf16", "cpu", cpu_flags=frozenset()) == "bf16"  # asked for: emulated, still right
    assert resolve_precision("fp32", "cpu", cpu_flags=frozenset({"avx512_bf16"})) == "fp32"
    with pytest.raises(ValueError, match="unknown precision 'fp16'; choose one of fp32, bf16, auto"):
        resolve_precision("fp16", "cpu")
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512_bf16 amx_tile\n\nprocessor\t: 1\n")
    assert read_cpu_flags(cpuinfo) == {"fpu", "sse2", "avx512_bf16", "amx_tile"}
    assert read_cpu_flags(tmp_path / "missing") == frozenset()
    assert native_bf16("cpu", read_cpu_flags(cpuinfo)) and not native_bf16("cpu", frozenset({"sse2"}))
    with pytest.raises(ValueError, match="unknown precision"):
        KOIDDPG("MlpPolicy", ContinuousCartPole(), precision="half")  # type: ignore[arg-type]


def snapshot(model):
    return (copy.deepcopy(model.policy.state_dict()), copy.deepcopy(model.actor.optimizer.state_dict()),
            copy.deepcopy(model.critic.optimizer.state_dict()))


def restore(model, state):
    policy, actor_optimizer, critic_optimizer = state
    model.policy.load_state_dict(policy)
    model.actor.optimizer.load_state_dict(actor_optimizer)
    model.critic.optimizer.load_state_dict(critic_optimizer)
    model._n_updates = 0


def one_update(model, precision, state):
    restore(model, state)
    model.resolved_precision = precision
    np.random.seed(1)  # noqa: NPY002 (SB3's buffers sample from NumPy's global generator)
    th.manual_seed(1)
    model.train(gradient_steps=4, batch_size=64)
    values = dict(model.logger.name_to_value)
    observations = th.as_tensor(model.replay_buffer.observations[:200, 0], dtype=th.float32)
    actions = th.as_tensor(model.replay_buffer.actions[:200, 0], dtype=th.float32)
    with th.no_grad():
        q = model.critic(observations, actions)[0]
    return values, q, [p.detach().clone() for p in model.critic.parameters()]


def test_bf16_updates_match_fp32_on_the_same_batches(cartpole_demo):
    model = model_with_data(cartpole_demo, precision="bf16")
    model.num_timesteps = 20_000  # past learning_starts: the actor updates too
    state = snapshot(model)
    fp32, q32, params32 = one_update(model, "fp32", state)
    bf16, q16, params16 = one_update(model, "bf16", state)
    assert bf16["train/critic_loss"] == pytest.approx(fp32["train/critic_loss"], rel=0.01)
    assert bf16["train/q_policy"] == pytest.approx(fp32["train/q_policy"], rel=0.01)
    # The Q-filter compares Q(s, pi) with Q(s, pi_bc), nearly tied just after BC: bf16's rounding flips a few.
    assert bf16["train/lambda"] == pytest.approx(fp32["train/lambda"], abs=0.1)
    assert th.allclose(q16, q32, rtol=0.01, atol=1e-3)
    assert not th.equal(q16, q32)  # bf16 did run: its rounding shows
    with model._autocast():
        assert model.critic(th.zeros((2, 4)), th.zeros((2, 1)))[0].dtype == th.bfloat16
    assert all(p.dtype == th.float32 for p in params16)  # fp32 master weights
    restore(model, state)  # the updates moved the weights the same way
    moved32 = th.cat([(a - b).flatten() for a, b in zip(params32, model.critic.parameters(), strict=True)])
    moved16 = th.cat([(a - b).flatten() for a, b in zip(params16, model.critic.parameters(), strict=True)])
    cosine = th.nn.functional.cosine_similarity(moved32, moved16, dim=0)
    assert cosine > 0.9


def test_bf16_bc_pretraining_fits_the_demo_like_fp32(cartpole_demo):
    errors = {}
    for precision in ("fp32", "bf16"):
        model = KOIDDPG("MlpPolicy", KOIRewardWrapper(ContinuousCartPole(max_steps=40), [cartpole_demo]),
                        demos=[cartpole_demo], precision=precision, **SMALL)
        model.pretrain_bc(steps=800, batch_size=64, learning_rate=1e-3)
        errors[precision] = model.demo_mse()
    assert errors["bf16"] < 5e-3 and errors["fp32"] < 5e-3


def test_a_bf16_model_saves_and_loads_into_fp32(cartpole_demo, tmp_path):
    model = model_with_data(cartpole_demo, precision="bf16")
    model.num_timesteps = 20_000
    model.train(gradient_steps=2, batch_size=64)
    assert model.resolved_precision == "bf16"
    model.save(tmp_path / "model.zip")
    loaded = KOIDDPG.load(tmp_path / "model.zip", custom_objects={"precision": "fp32"})
    assert loaded.precision == "fp32" and loaded.resolved_precision == "fp32"
    assert all(p.dtype == th.float32 for p in loaded.policy.parameters())
    observations = np.random.default_rng(0).normal(size=(8, 4)).astype(np.float32)
    np.testing.assert_allclose(loaded.predict(observations, deterministic=True)[0],
                               model.predict(observations, deterministic=True)[0], rtol=1e-6)
    assert KOIDDPG.load(tmp_path / "model.zip").resolved_precision == "bf16"


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_end_to_end_then_load_on_cpu(tmp_path):
    from koi_sb3.runs.config import config_for_protocol
    from koi_sb3.runs.pipeline import train

    config = config_for_protocol("fixed-variation", steps=600, bc_steps=50, learning_starts=200, eval_every=300,
                                 eval_episodes=1, max_episode_steps=60, batch_size=64, device="cuda",
                                 precision="auto")
    result = train(config, tmp_path / "run")
    assert result.final_evaluation is not None
    loaded = KOIDDPG.load(tmp_path / "run" / "final_model.zip", device="cpu")
    assert next(loaded.policy.parameters()).device.type == "cpu"
    action, _ = loaded.predict(np.zeros(39, dtype=np.float32), deterministic=True)
    assert action.shape == (4,)

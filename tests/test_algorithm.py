import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from envs import ContinuousCartPole
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from koi_sb3 import KOIDDPG, KOIRewardWrapper
from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer

# The public code's learner (no proposals, no RLPD pieces) unless a test asks for more; small budgets.
SMALL = {"learner": "paper", "learning_starts": 50, "batch_size": 32, "buffer_size": 2000, "seed": 0}


def wrapped_cartpole(demo, max_steps=40, **kwargs):
    return KOIRewardWrapper(ContinuousCartPole(max_steps=max_steps), [demo], **kwargs)


def test_bc_pretraining_fits_the_demo(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    before = model.demo_mse()
    losses = model.pretrain_bc(steps=1500, batch_size=64, learning_rate=1e-3)
    assert len(losses) == 1500
    assert model.demo_mse() < 2e-3 < before
    for target, actor in zip(model.actor_target.parameters(), model.actor.parameters(), strict=True):
        assert th.equal(target, actor)
    for frozen, actor in zip(model.bc_actor.parameters(), model.actor.parameters(), strict=True):
        assert th.equal(frozen, actor) and not frozen.requires_grad


def test_bc_pretraining_loss_is_the_mean_over_every_draw(cartpole_demo):
    # Rows drawn twice go through the actor once with weight 2: the loss is F.mse_loss over the 256 draws.
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    reference = copy.deepcopy(model.actor)
    optimizer = th.optim.Adam(reference.parameters(), lr=1e-3, fused=True)
    th.manual_seed(3)
    losses = model.pretrain_bc(steps=3, batch_size=256, learning_rate=1e-3)
    th.manual_seed(3)
    for loss in losses:
        index = th.randint(len(model.demo_observations), (256,))
        assert len(th.unique(index)) < 256  # the demo (60 steps) is shorter than the batch: rows repeat
        expected = th.nn.functional.mse_loss(reference(model.demo_observations[index]), model.demo_actions[index])
        assert loss == pytest.approx(expected.item(), rel=1e-5)
        optimizer.zero_grad()
        expected.backward()
        optimizer.step()
    for trained, expected_parameter in zip(model.actor.parameters(), reference.parameters(), strict=True):
        assert th.allclose(trained, expected_parameter, atol=1e-6)


def test_pretrain_without_demos_is_an_error(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), **SMALL)
    with pytest.raises(ValueError, match="needs demonstrations"):
        model.pretrain_bc(steps=1)


def test_qfilter_lambda_matches_hand_computed_value(cartpole_demo):
    # Linear actor and critic so that pi(s) = tanh(s0), pi_bc(s) = tanh(-s0) and Q(s, a) = a:
    # Q(s, pi_bc(s)) > Q(s, pi(s)) exactly where s0 < 0.
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo],
                    policy_kwargs={"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, **SMALL)
    with th.no_grad():
        for actor, sign in ((model.actor, 1.0), (model.bc_actor, -1.0)):
            linear = actor.mu[0]
            linear.weight.zero_()
            linear.weight[0, 0] = sign
            linear.bias.zero_()
        q_linear = model.critic.q_networks[0][0]
        q_linear.weight.zero_()
        q_linear.weight[0, 4] = 1.0
        q_linear.bias.zero_()
    observations = th.zeros((5, 4))
    observations[:, 0] = th.tensor([-1.0, -2.0, 3.0, 0.5, -0.1])
    q_policy = model.critic.q1_forward(observations, model.actor(observations))
    assert model.bc_weight(observations, q_policy).item() == pytest.approx(3 / 5)


def test_other_lambda_modes(cartpole_demo):
    env = wrapped_cartpole(cartpole_demo)
    observations = th.zeros((4, 4))
    q = th.zeros((4, 1))
    assert KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], bc_weight_mode="constant",
                   **SMALL).bc_weight(observations, q).item() == pytest.approx(0.9)
    assert KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], bc_weight_mode="off",
                   **SMALL).bc_weight(observations, q).item() == 0.0
    linear = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], bc_weight_mode="linear",
                     **SMALL)
    linear.bc_linear_schedule = (1.0, 0.1, 100)
    linear.num_timesteps = 50
    assert linear.bc_weight(observations, q).item() == pytest.approx(0.55)
    with pytest.raises(ValueError, match="unknown bc_weight_mode"):
        KOIDDPG("MlpPolicy", env, bc_weight_mode="always", **SMALL)  # type: ignore[arg-type]


class NaNReward(gym.Wrapper):
    """Per-step reward NaN: any transition sampled before its OT reward is written would carry it."""

    def step(self, action):
        observation, _, terminated, truncated, info = self.env.step(action)
        return observation, float("nan"), terminated, truncated, info


class RecordingBuffer(EpisodeRewardReplayBuffer):
    sampled_rewards: list

    def samples_at(self, rows, env_indices, env=None):
        batch = super().samples_at(rows, env_indices, env)
        self.__dict__.setdefault("sampled_rewards", []).append(batch.rewards.numpy().copy())
        return batch


def test_no_gradient_step_sees_an_unwritten_reward(cartpole_demo):
    def make(max_steps):
        return lambda: KOIRewardWrapper(NaNReward(ContinuousCartPole(max_steps=max_steps)), [cartpole_demo],
                                        step_reward="env")

    vec_env = DummyVecEnv([make(17), make(40)])  # episodes end at different steps in the two envs
    model = KOIDDPG("MlpPolicy", vec_env, demos=[cartpole_demo], learning_starts=0, batch_size=64,
                    buffer_size=150, train_freq=1, seed=0)  # a small buffer: it wraps many times
    model.replay_buffer = RecordingBuffer(150, vec_env.observation_space, vec_env.action_space,
                                          model.device, n_envs=2, n_steps=3, gamma=model.gamma)
    model.learn(1200)
    sampled = np.concatenate(model.replay_buffer.sampled_rewards)
    assert len(model.replay_buffer.sampled_rewards) > 400
    assert np.isfinite(sampled).all()
    assert np.isnan(model.replay_buffer.rewards[~model.replay_buffer.ready[:150]]).any()  # pending rows exist


@pytest.mark.parametrize("mode", ["qfilter", "constant", "linear", "off"])
def test_short_learn_with_each_lambda_mode(cartpole_demo, mode):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], bc_weight_mode=mode, **SMALL)
    model.set_logger(configure(None, []))
    model.pretrain_bc(steps=50)
    model.learn(300)
    assert model.num_timesteps == 300
    values = model.logger.name_to_value
    assert "train/critic_loss" in values and np.isfinite(values["train/actor_loss"])
    if mode != "off":
        assert "train/lambda" in values


def test_policy_acts_from_the_first_step_without_random_warmup(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], exploration_std=0.0,
                    learning_starts=1000, batch_size=32, buffer_size=500, seed=0)
    model.pretrain_bc(steps=200, learning_rate=1e-3)
    model.learn(60)
    buffer = model.replay_buffer
    observations = buffer.observations[:60, 0]
    predicted, _ = model.predict(observations, deterministic=True)
    np.testing.assert_allclose(buffer.actions[:60, 0], model.policy.scale_action(predicted), atol=1e-5)


def test_save_load_round_trip(cartpole_demo, tmp_path):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    model.pretrain_bc(steps=100)
    model.learn(200)
    path = tmp_path / "model.zip"
    model.save(path)
    import zipfile

    with zipfile.ZipFile(path) as archive:
        assert "pytorch_variables.pth" in archive.namelist()
        assert "demo_observations" not in archive.read("data").decode()
    loaded = KOIDDPG.load(path, env=wrapped_cartpole(cartpole_demo))
    observations = cartpole_demo.observations[:10].astype(np.float32)
    np.testing.assert_allclose(loaded.predict(observations, deterministic=True)[0],
                               model.predict(observations, deterministic=True)[0], atol=1e-6)
    assert th.equal(loaded.demo_observations, model.demo_observations)
    assert th.equal(loaded.demo_actions, model.demo_actions)
    for a, b in zip(loaded.bc_actor.parameters(), model.bc_actor.parameters(), strict=True):
        assert th.equal(a, b)
    assert loaded.bc_weight_mode == model.bc_weight_mode
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 300


def test_real_metaworld_short_run(tmp_path):
    from koi_sb3.keystates import InfoFlagSemantic, compute_key_states
    from koi_sb3.ot.features import Standardizer
    from koi_sb3.suites.metaworld.env import make_metaworld_env, record_expert_demo

    demo = record_expert_demo("drawer-open-v3", seed=0, max_steps=100, render=False)
    assert demo is not None
    keys = compute_key_states(demo, InfoFlagSemantic(), motion="state")
    env = KOIRewardWrapper(make_metaworld_env("drawer-open-v3", seed=0, max_steps=100), [demo], [keys.weights],
                           featurizer=Standardizer.fit([demo.observations]))
    model = KOIDDPG("MlpPolicy", env, demos=[demo], learning_starts=200, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain_bc(steps=200)
    model.learn(1000, log_interval=1)
    assert model.num_timesteps == 1000 and model.replay_buffer.num_ready == 1000
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for metric in ("rollout/success_rate", "rollout/ot_reward_mean", "train/lambda", "train/bc_loss", "bc/loss"):
        assert metric in header


def test_bc_loss_forms_match_their_formulas(cartpole_demo):
    env = wrapped_cartpole(cartpole_demo)
    observations = th.as_tensor(cartpole_demo.observations[:8], dtype=th.float32)
    targets = th.full((8, 1), 0.25)
    nll_model = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], exploration_std=0.1, **SMALL)
    error = targets - nll_model.actor(observations)
    expected = (error**2 / (2 * 0.01) + np.log(0.1) + 0.5 * np.log(2 * np.pi)).sum(1).mean()
    assert nll_model.bc_loss(observations, targets).item() == pytest.approx(expected.item(), rel=1e-5)
    norm_model = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], bc_loss_form="norm", **SMALL)
    error = targets - norm_model.actor(observations)
    assert norm_model.bc_loss(observations, targets).item() == pytest.approx(error.abs().mean().item(), rel=1e-5)


def test_qfilter_uses_the_current_bc_actor_for_sampled_slots(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    model.learn(200)
    rows, envs = model.replay_buffer.sample_slots(64)
    observations = model.replay_buffer.samples_at(rows, envs).observations
    with th.no_grad():
        np.testing.assert_allclose(model._bc_actions_at(rows, envs), model.bc_actor(observations), atol=1e-6)
    model.pretrain_bc(steps=50, learning_rate=1e-2)  # a new BC actor: stored pi_bc actions are stale
    with th.no_grad():
        np.testing.assert_allclose(model._bc_actions_at(rows, envs), model.bc_actor(observations), atol=1e-6)


def test_bc_term_equals_the_mean_over_the_sampled_demo_batch(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], bc_weight_mode="constant",
                    **SMALL)
    observations = th.as_tensor(np.tile(cartpole_demo.observations, (2, 1))[:100], dtype=th.float32)
    th.manual_seed(5)
    _, stats = model.actor_loss(observations)
    th.manual_seed(5)
    index = th.randint(len(model.demo_observations), (100,))  # the draw actor_loss makes
    with th.no_grad():
        expected = model.bc_loss(model.demo_observations[index], model.demo_actions[index])
    assert len(th.unique(index)) < 100  # the demo (60 steps) is shorter than the batch: rows repeat
    assert stats["bc_loss"] == pytest.approx(expected.item(), rel=1e-5)


# ---- the public code's learner ------------------------------------------------------------------

def test_target_policy_smoothing_is_on_and_clipped(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    assert (model.target_policy_noise, model.target_noise_clip) == (0.1, 0.3)
    observations = th.zeros((4000, 4))
    with th.no_grad():
        clean = model.actor_target(observations)
        noise = model.target_actions(observations) - clean
    assert noise.abs().max() <= 0.3 + 1e-6
    assert noise.std() == pytest.approx(0.1, rel=0.1)  # a clip at 3 std barely changes it
    assert (noise.abs() > 0.29).any()  # the clip is reached
    model.target_policy_noise = 0.0
    assert th.equal(model.target_actions(observations), clean.clamp(-1, 1))


def test_straight_through_clamp_passes_gradients():
    from koi_sb3.learner.algorithm import straight_through_clamp

    x = th.tensor([-2.0, -0.5, 0.5, 3.0], requires_grad=True)
    y = straight_through_clamp(x)
    (y * th.tensor([1.0, 2.0, 3.0, 4.0])).sum().backward()
    assert y.tolist() == [-1.0, -0.5, 0.5, 1.0]
    assert x.grad.tolist() == [1.0, 2.0, 3.0, 4.0]


def test_actor_loss_gives_q_gradient_to_out_of_range_actions(cartpole_demo):
    # Q(s, a) = a and pi(s) = bias = 0.95: with noise almost every sampled action leaves [-1, 1]
    # on the positive side. A hard clamp would zero the gradient there; the straight-through clamp keeps it.
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], bc_weight_mode="off",
                    policy_kwargs={"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, **SMALL)
    model.actor_noise_std = 10.0
    with th.no_grad():
        model.actor.mu[0].weight.zero_()
        model.actor.mu[0].bias.fill_(float(np.arctanh(0.95)))
        q_linear = model.critic.q_networks[0][0]
        q_linear.weight.zero_()
        q_linear.weight[0, 4] = 1.0
        q_linear.bias.zero_()
    loss, _ = model.actor_loss(th.zeros((256, 4)))
    loss.backward()
    gradient = model.actor.mu[0].bias.grad.item()
    # d(-mean Q)/d bias = -(1 - tanh^2) on every row with the straight-through clamp.
    assert gradient == pytest.approx(-(1 - 0.95**2), rel=1e-4)


def test_diagnostics_sign_on_a_toy_problem(cartpole_demo):
    from koi_sb3.learner.algorithm import discounted_returns

    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo, max_steps=20), demos=[cartpole_demo],
                    learning_starts=10_000, batch_size=32, buffer_size=2000, seed=0)
    model.learn(100)  # five 20-step episodes in the buffer, no update
    stats = model.diagnostics()
    buffer = model.replay_buffer
    episode = buffer.recent_episodes(1)[0]
    expected = discounted_returns(buffer.rewards[episode.rows, episode.env_index], model.gamma)
    assert expected[-1] == pytest.approx(buffer.rewards[episode.rows[-1], episode.env_index])
    assert stats["mc_return"] < 0 and stats["reward_scale"] > 0 and stats["demo_mse"] >= 0
    assert 0.0 <= stats["frac_policy_preferred"] <= 1.0 and stats["policy_shift"] == pytest.approx(0.0, abs=1e-6)
    for bias, sign in ((50.0, 1), (-50.0, -1)):  # a critic that says +50 (or -50) everywhere
        with th.no_grad():
            for q_net in model.critic.q_networks:
                q_net[-1].weight.zero_()
                q_net[-1].bias.fill_(bias)
        stats = model.diagnostics()
        assert np.sign(stats["overestimation"]) == sign
        assert stats["q_data"] == pytest.approx(bias)


def test_demo_transitions_carry_their_self_matched_n_step_returns(cartpole_demo):
    env = wrapped_cartpole(cartpole_demo, max_steps=20)
    model = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], demo_batch_fraction=0.25, learning_starts=40,
                    batch_size=32, buffer_size=2000, seed=0)
    assert model._demo_batch(32) is None  # no reward scale before the first episode ends
    model.learn(60)
    rewards = env.demo_rewards()[0]
    assert rewards.shape == (cartpole_demo.num_steps,) and (rewards <= 0).all()
    batch = model._demo_batch(32)
    assert batch.observations.shape == (8, 4) and batch.dones.sum() == 0
    full = model._demo_transitions
    gamma = model.gamma
    assert full.rewards[0, 0].item() == pytest.approx(rewards[0] + gamma * rewards[1] + gamma**2 * rewards[2], rel=1e-5)
    assert full.rewards[-1, 0].item() == pytest.approx(rewards[-1], rel=1e-5)  # the look-ahead stops at the end
    assert full.discounts[-1, 0].item() == pytest.approx(gamma)
    assert th.allclose(full.next_observations[-1], th.as_tensor(cartpole_demo.observations[-1], dtype=th.float32))
    assert th.allclose(full.actions, model.demo_actions)


def test_layer_norm_critic_trains_saves_and_loads(cartpole_demo, tmp_path):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo],
                    policy_kwargs={"critic_layer_norm": True}, demo_batch_fraction=0.5, **SMALL)
    model.learn(120)
    assert any(isinstance(m, th.nn.LayerNorm) for m in model.critic_target.q_networks[0])
    model.save(tmp_path / "m.zip")
    loaded = KOIDDPG.load(tmp_path / "m.zip")
    assert loaded.demo_batch_fraction == 0.5 and th.equal(loaded.demo_states, model.demo_states)
    for a, b in zip(loaded.critic.parameters(), model.critic.parameters(), strict=True):
        assert th.equal(a, b)


def test_a_user_reset_between_learn_calls_drops_the_partial_episode(cartpole_demo):
    env = wrapped_cartpole(cartpole_demo, max_steps=40)
    model = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], learning_starts=20, batch_size=16, buffer_size=1000,
                    seed=0)
    model.learn(50)
    buffer = model.replay_buffer
    reset_at = buffer.pos  # the row SB3 fills next, from its stale last observation
    partial_from = int(np.flatnonzero(buffer.dones[:reset_at, 0]).max()) + 1
    assert partial_from < reset_at  # an episode was open at the reset
    model.get_env().reset()  # behind SB3's back
    model.learn(50, reset_num_timesteps=False)  # used to fail: "got N rewards for an episode of M stored steps"
    ready, dones = buffer.ready[:buffer.pos, 0], buffer.dones[:buffer.pos, 0]
    last_done = int(np.flatnonzero(dones).max())
    assert not ready[partial_from:reset_at + 1].any()  # the partial episode and the stale first row
    assert ready[:partial_from].all() and ready[reset_at + 1:last_done + 1].all()
    assert np.isfinite(buffer.rewards[:buffer.pos, 0][ready]).all()


def _raw_reward_recorder():
    """A callback that keeps each finished episode's unscaled OT rewards (``.raw``), in the order they end."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RawRewards(BaseCallback):
        def __init__(self):
            super().__init__()
            self.raw = []

        def _on_step(self):
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                if done:
                    self.raw.append(info["koi"]["raw_rewards"])
            return True

    return RawRewards()


def test_one_reward_scale_per_run_shared_by_every_env(cartpole_demo):
    envs = DummyVecEnv([lambda k=k: wrapped_cartpole(cartpole_demo, max_steps=20 + 7 * k) for k in range(4)])
    model = KOIDDPG("MlpPolicy", envs, demos=[cartpole_demo], learning_starts=10_000, batch_size=16,
                    buffer_size=2000, seed=0)
    recorder = _raw_reward_recorder()
    model.learn(400, callback=recorder)
    scale = model.replay_buffer.reward_scale
    assert scale > 0 and envs.get_attr("scaler")[0].scale == scale
    assert all(scaler.scale == scale for scaler in envs.get_attr("scaler"))
    assert float(recorder.raw[0].sum()) * scale == pytest.approx(-10.0, rel=1e-5)  # the first episode sums to -10
    stored = model.replay_buffer.rewards[model.replay_buffer.ready]
    raw = np.concatenate(recorder.raw)
    assert stored.sum() == pytest.approx(raw.sum() * scale, rel=1e-4)  # every episode, every env: raw x one scale


def test_the_reward_scale_is_saved_with_the_model(cartpole_demo, tmp_path):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    model.learn(100)
    scale = model.replay_buffer.reward_scale
    model.save(tmp_path / "m.zip")
    fresh = wrapped_cartpole(cartpole_demo)
    assert fresh.scaler.scale is None
    loaded = KOIDDPG.load(tmp_path / "m.zip", env=fresh)
    assert fresh.scaler.scale == scale and loaded.replay_buffer.reward_scale == scale
    loaded.learn(60, reset_num_timesteps=False)
    assert fresh.scaler.scale == scale  # not re-fixed by the fresh wrapper's first episode


@pytest.mark.parametrize("lam", [0.3, 1.0])
def test_actor_loss_matches_its_formula_at_a_fixed_lambda(cartpole_demo, lam):
    from koi_sb3.learner.algorithm import straight_through_clamp

    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], bc_weight_mode="constant",
                    **SMALL)
    model.bc_constant = lam
    # One repeated demo row, so the drawn demo batch cannot change the BC term.
    model.demo_observations = th.full((7, 4), 0.1)
    model.demo_actions = th.full((7, 1), 0.5)
    observations = th.randn((32, 4))
    th.manual_seed(0)
    loss, _ = model.actor_loss(observations)
    th.manual_seed(0)  # the same draws: the demo rows, then the action noise
    th.randint(7, (32,))
    actions = model.actor(observations)
    actions = straight_through_clamp(actions + (th.randn_like(actions) * 0.1).clamp(-0.3, 0.3))
    q = model._q(observations, actions).mean()
    std = 0.1
    error = model.demo_actions[:1] - model.actor(model.demo_observations[:1])
    bc = (error.pow(2) / (2 * std**2) + np.log(std) + 0.5 * np.log(2 * np.pi)).sum()
    assert loss.item() == pytest.approx((-(1 - lam) * q + model.bc_alpha * lam * bc).item(), rel=1e-5)
    if lam == 1.0:  # no gradient through Q: the actor's gradient is the BC term's alone
        model.actor.zero_grad()
        model.actor_loss(observations)[0].backward()
        from_loss = [p.grad.clone() for p in model.actor.parameters()]
        model.actor.zero_grad()
        (model.bc_alpha * bc).backward()
        for a, b in zip(from_loss, (p.grad for p in model.actor.parameters()), strict=True):
            assert th.allclose(a, b, atol=1e-7)


def test_vecnormalize_with_reward_normalisation_is_refused(cartpole_demo):
    from stable_baselines3.common.vec_env import VecNormalize

    env = DummyVecEnv([lambda: wrapped_cartpole(cartpole_demo)])
    with pytest.raises(ValueError, match="norm_reward=True"):
        KOIDDPG("MlpPolicy", VecNormalize(env), demos=[cartpole_demo], **SMALL)
    model = KOIDDPG("MlpPolicy", VecNormalize(env, norm_reward=False), demos=[cartpole_demo], **SMALL)
    model.learn(100)
    assert np.isfinite(model.replay_buffer.rewards[model.replay_buffer.ready]).all()


class ReplayObservations(gym.Env):
    """Emits a fixed sequence of observations, whatever the actions; truncates at its end."""

    def __init__(self, observations):
        self.observations = np.asarray(observations, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, self.observations.shape[1:], np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self.observations[0], {}

    def step(self, action):
        self.t += 1
        return self.observations[self.t], 0.0, False, self.t == len(self.observations) - 1, {}


def test_each_transition_gets_the_reward_of_the_state_it_reached(cartpole_demo):
    # An episode that copies the demo but for one state far off: that step's transition gets the lowest reward.
    far = 17
    states = cartpole_demo.observations.copy()
    states[far + 1] = states[far + 1] + np.array([4.0, -30.0, 0.4, 30.0])  # reached by action `far`
    env = KOIRewardWrapper(ReplayObservations(states), [cartpole_demo])
    model = KOIDDPG("MlpPolicy", env, demos=[cartpole_demo], learning_starts=10_000, batch_size=16,
                    buffer_size=2000, seed=0)
    model.learn(cartpole_demo.num_steps)
    buffer = model.replay_buffer
    rewards = buffer.rewards[: cartpole_demo.num_steps, 0]
    assert buffer.ready[: cartpole_demo.num_steps, 0].all()
    assert int(np.argmin(rewards)) == far
    assert np.allclose(buffer.next_observations[far, 0], states[far + 1])


def linear_opposite_policies(model):
    """pi(s) = tanh(s0), pi_bc(s) = tanh(-s0) and Q(s, a) = a, for the critic and its target."""
    with th.no_grad():
        for actor, sign in ((model.actor, 1.0), (model.actor_target, 1.0), (model.bc_actor, -1.0)):
            linear = actor.mu[0]
            linear.weight.zero_()
            linear.weight[0, 0] = sign
            linear.bias.zero_()
        for critic in (model.critic, model.critic_target):
            q_linear = critic.q_networks[0][0]
            q_linear.weight.zero_()
            q_linear.weight[0, 4] = 1.0
            q_linear.bias.zero_()


def test_bc_proposals_act_and_bootstrap_with_the_action_the_critic_prefers(cartpole_demo):
    shapes = {"policy_kwargs": {"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, "target_policy_noise": 0.0}
    plain = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **shapes, **SMALL)
    ibrl = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], proposals="ibrl",
                   **shapes, **SMALL)
    observations = th.zeros((5, 4))
    s0 = th.tensor([-1.0, -2.0, 3.0, 0.5, -0.1])
    observations[:, 0] = s0
    for model in (plain, ibrl):
        linear_opposite_policies(model)
    with th.no_grad():
        # pi_bc wins exactly where s0 < 0, and then the action is tanh(-s0) = tanh(|s0|).
        assert th.allclose(ibrl.select_actions(observations)[:, 0], th.tanh(s0.abs()))
        assert th.allclose(plain.select_actions(observations)[:, 0], th.tanh(s0))
        assert th.allclose(ibrl.next_values(observations)[:, 0], th.tanh(s0.abs()))
        assert th.allclose(plain.next_values(observations)[:, 0], th.tanh(s0))
    actions, _ = ibrl.predict(observations.numpy(), deterministic=True)
    expected = ibrl.policy.unscale_action(np.tanh(np.abs(s0.numpy()))[:, None])
    np.testing.assert_allclose(actions, expected, rtol=1e-5)
    single, _ = ibrl.predict(observations[1].numpy(), deterministic=True)  # one unbatched observation
    assert single.shape == ibrl.action_space.shape
    assert "_predict" not in vars(ibrl.policy)  # the override lasts one call


def test_one_critic_pass_scores_both_proposals_as_two_passes_would(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], proposals="ibrl", **SMALL)
    th.manual_seed(0)
    observations, first, second = th.randn((7, 4)), th.rand((7, 1)) * 2 - 1, th.rand((7, 1)) * 2 - 1
    with th.no_grad():
        q_first, q_second = model._q_of_both(observations, first, second)
        for q, actions in ((q_first, first), (q_second, second)):
            assert q.shape == (7, 1) and th.allclose(q, model._q(observations, actions), atol=1e-6)


def test_bc_proposals_do_not_ask_the_critic_while_the_actor_is_bc(cartpole_demo):
    # Before the actor's first update both proposals are one action: the critic is not run, the choice
    # is "none" (-1) for the margin's calibration, and the action is that action.
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo],
                    proposals="calibrated-mixed", **SMALL)
    model.pretrain_bc(steps=5)
    calls = []
    hook = model.critic.register_forward_hook(lambda *_: calls.append(1))
    observations = th.randn((6, 4))
    model.proposals.acting = True
    with th.no_grad():
        assert th.equal(model.select_actions(observations), model.actor(observations))
    assert calls == [] and model.proposals.last_choice.tolist() == [-1] * 6
    with th.no_grad():
        model.actor.mu[0].bias.add_(0.5)  # the actor moves: now the critic chooses
        model.select_actions(observations)
    hook.remove()
    model.proposals.acting = False
    assert calls == [1]  # one pass for both proposals
    assert set(model.proposals.last_choice.tolist()) <= {0, 1}


def test_bc_proposals_learn_save_and_load(cartpole_demo, tmp_path):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], proposals="ibrl", **SMALL)
    model.pretrain_bc(steps=20)
    model.learn(150)
    assert model.num_timesteps == 150 and model._n_updates > 0
    model.save(tmp_path / "model.zip")
    loaded = KOIDDPG.load(tmp_path / "model.zip", env=wrapped_cartpole(cartpole_demo))
    assert loaded.proposals.mode == "ibrl"
    observations = th.as_tensor(np.random.default_rng(0).normal(size=(16, 4)), dtype=th.float32)
    with th.no_grad():
        assert th.allclose(loaded.select_actions(observations), model.select_actions(observations))


def test_adam_runs_its_fused_kernel_unless_told_otherwise(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    assert model.actor.optimizer.defaults["fused"] and model.critic.optimizer.defaults["fused"]
    plain = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo],
                    policy_kwargs={"optimizer_kwargs": {"fused": False}}, **SMALL)
    assert not plain.actor.optimizer.defaults["fused"]
    sgd = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo],
                  policy_kwargs={"optimizer_class": th.optim.SGD}, **SMALL)
    assert isinstance(sgd.actor.optimizer, th.optim.SGD)


def test_proposal_margin_holds_bc_until_the_actor_beats_it_by_the_margin(cartpole_demo):
    shapes = {"policy_kwargs": {"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, "target_policy_noise": 0.0}
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], proposals="ibrl",
                    **shapes, **SMALL)
    model.proposals.margin = 1.0  # a margin the calibration would have measured
    linear_opposite_policies(model)  # Q(s, pi(s)) - Q(s, pi_bc(s)) = 2 tanh(s0)
    observations = th.zeros((4, 4))
    s0 = th.tensor([-1.0, 2.0, 0.5, 0.6])  # 2 tanh(s0): -1.52, 1.93, 0.92, 1.07
    observations[:, 0] = s0
    actor_wins = th.tensor([False, True, False, True])[:, None]
    with th.no_grad():
        expected = th.where(actor_wins, th.tanh(s0)[:, None], th.tanh(-s0)[:, None])
        assert th.allclose(model.select_actions(observations), expected)
        assert th.allclose(model.next_values(observations), expected)  # the target bootstraps with the same rule
        model.proposals.margin = 0.0  # IBRL's rule: the larger Q
        assert th.allclose(model.next_values(observations), th.tanh(s0.abs())[:, None])


def test_calibrated_margin_is_the_critics_excess_over_the_returns_on_the_actors_steps(cartpole_demo, tmp_path):
    shapes = {"policy_kwargs": {"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, "target_policy_noise": 0.0}
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo, max_steps=20), demos=[cartpole_demo],
                    learner="paper", proposals="calibrated-mixed", learning_starts=10_000, batch_size=16,
                    buffer_size=2000, seed=0, **shapes)
    model.proposals.WINDOW = 5
    model.learn(40)  # no update: the actor is still BC's copy, so its proposal is BC's and no choice is made
    buffer = model.replay_buffer
    copied = buffer.pos
    assert copied == 40 and (model.proposals.chosen[:copied, 0] == -1).all()
    with th.no_grad():  # the actor leaves BC's copy, as at its first update; the critic and both policies stay fixed
        model.actor.mu[0].bias.add_(0.5)
    model.learn(100, reset_num_timesteps=False)  # five more episodes
    episodes = buffer.recent_episodes(5)
    rows = np.concatenate([e.rows for e in episodes])
    assert rows.min() >= copied
    columns = np.zeros(len(rows), dtype=np.int64)
    observations = th.as_tensor(buffer.observations[rows, 0], dtype=th.float32)
    with th.no_grad():  # each step recorded which proposal acted: the one with the larger Q
        q_bc = model._q(observations, model.bc_actor(observations))
        use_bc = q_bc > model._q(observations, model.actor(observations))
    np.testing.assert_array_equal(model.proposals.chosen[rows, 0], use_bc[:, 0].numpy().astype(np.int8))
    assert model.proposals.margin == 0.0 and model.proposals.record == {}  # not calibrated before learning_starts

    taken = buffer.actions[rows, 0, 0]
    actor = taken > np.median(taken)
    model.proposals.chosen[rows, 0] = (~actor).astype(np.int8)  # the actor "acted" on the larger half of the actions
    returns = buffer.returns_to_go_at(rows, columns)[:, 0]
    with th.no_grad():
        for critic in (model.critic, model.critic_target):
            critic.q_networks[0][0].weight.zero_()
            critic.q_networks[0][0].bias.zero_()
    # Q = 0 everywhere (the end values too): the gaps are minus the returns the steps got.
    expected = max(0.0, float(returns[~actor].mean() - returns[actor].mean()))
    assert min(actor.sum(), (~actor).sum()) >= 30
    assert model.proposals.calibrate(model, min_steps=30) == pytest.approx(expected, abs=1e-5)
    assert model.proposals.record["actor_share"] == pytest.approx(float(actor.mean()))
    assert model.proposals.record["gap_bc"] == pytest.approx(-float(returns[~actor].mean()), abs=1e-5)
    with th.no_grad():  # Q(s, a) = 50 a: the actor's steps (the larger actions) rated above BC's
        model.critic.q_networks[0][0].weight[0, 4] = 50.0
    overrated = model.proposals.calibrate(model, min_steps=30)
    assert overrated > expected + 1.0
    assert model.proposals.record["gap_actor"] > model.proposals.record["gap_bc"]
    model.proposals.chosen[rows, 0] = 1  # no actor step in the window: the margin stays as it was
    assert model.proposals.calibrate(model, min_steps=30) == overrated and model.proposals.record["actor_share"] == 0.0

    linear_opposite_policies(model)  # Q(s, pi(s)) - Q(s, pi_bc(s)) = 2 tanh(s0): 0.92 at s0 = 0.5
    states = th.zeros((1, 4))
    states[0, 0] = 0.5
    model.proposals.margin, model.proposals.acting = 1.0, True
    with th.no_grad():
        for episode_num, expected_action in ((0, -0.5), (3, 0.5)):  # every 4th episode is a probe: no margin
            model._episode_num = episode_num
            assert th.allclose(model.select_actions(states), th.tanh(th.tensor([[expected_action]])))
        model.proposals.acting = False  # evaluation and targets keep the margin in every episode
        assert th.allclose(model.select_actions(states), th.tanh(th.tensor([[-0.5]])))
    model.proposals.acting = False
    model.save(tmp_path / "margin.zip")  # the margin travels with the model; the per-slot choices do not
    loaded = KOIDDPG.load(tmp_path / "margin.zip")
    assert loaded.proposals.margin == 1.0 and (loaded.proposals.chosen == -1).all()
    assert loaded.proposals.chosen.shape == (loaded.buffer_size, 1)
    with pytest.raises(ValueError, match="unknown proposals 'bogus'; choose one of off, ibrl, calibrated"):
        KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), proposals="bogus", **SMALL)


def test_pure_margin_probes_play_one_proposal_each_and_alone_set_the_margin(cartpole_demo):
    shapes = {"policy_kwargs": {"net_arch": {"pi": [], "qf": []}, "n_critics": 1}, "target_policy_noise": 0.0}
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo, max_steps=20), demos=[cartpole_demo],
                    learner="paper", proposals="calibrated", learning_starts=10_000, batch_size=16, buffer_size=2000,
                    seed=0, **shapes)
    model.proposals.PROBE_EVERY = 2
    linear_opposite_policies(model)  # the two proposals differ on every state; Q(s, pi) - Q(s, pi_bc) <= 2
    model.proposals.margin = 100.0  # outside the probes BC's proposal acts everywhere
    model.learn(200)
    episodes = model.replay_buffer.recent_episodes(20)
    assert 8 <= len(episodes) < 20  # every finished episode of the run, the first one included
    for number, episode in enumerate(episodes):
        codes = model.proposals.chosen[episode.rows, 0]
        probe = (number + 1) % 2 == 0  # every 2nd episode; the probes alternate actor, BC, actor, ...
        expected = (2 if (number + 1) // 2 % 2 else 3) if probe else 1
        assert (codes == expected).all(), (number, codes)

    buffer = model.replay_buffer
    rows = np.concatenate([e.rows for e in episodes])
    codes = model.proposals.chosen[rows, 0]
    returns = buffer.returns_to_go_at(rows, np.zeros(len(rows), dtype=np.int64))[:, 0]
    with th.no_grad():  # Q = 0 everywhere (the end values too): each gap is minus the return the step got
        for critic in (model.critic, model.critic_target):
            critic.q_networks[0][0].weight.zero_()
    # Only the pure probes count: the actor's probes against BC's, not BC's steps of the other episodes.
    expected = max(0.0, float(returns[codes == 3].mean() - returns[codes == 2].mean()))
    assert model.proposals.calibrate(model, min_steps=20) == pytest.approx(expected, abs=1e-5)
    assert model.proposals.record["gap_bc"] == pytest.approx(-float(returns[codes == 3].mean()), abs=1e-5)
    assert model.proposals.record["actor_share"] == pytest.approx(float((codes == 2).mean()))

    linear_opposite_policies(model)
    states = th.zeros((1, 4))
    states[0, 0] = 0.5  # Q(s, pi(s)) - Q(s, pi_bc(s)) = 0.92, under the margin of 100
    model.proposals.margin, model._episode_num = 100.0, 1  # the 2nd episode: the actor's probe
    with th.no_grad():
        model.proposals.acting = True
        assert th.allclose(model.select_actions(states), th.tanh(th.tensor([[0.5]])))
        model.proposals.acting = False  # evaluation and targets keep the margin in every episode
        assert th.allclose(model.select_actions(states), th.tanh(th.tensor([[-0.5]])))


def test_set_training_mode_skips_the_walk_only_when_actor_and_critic_are_already_in_that_mode(cartpole_demo,
                                                                                            monkeypatch):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
    walks = []
    original = th.nn.Module.train

    def train(module, mode=True):
        if module is model.actor or module is model.critic:
            walks.append(mode)
        return original(module, mode)

    monkeypatch.setattr(th.nn.Module, "train", train)
    model.policy.set_training_mode(True)
    walks.clear()
    model.policy.set_training_mode(False)
    model.policy.set_training_mode(False)
    assert walks == [False, False]  # the first call walks actor and critic; the second finds them in that mode
    model.actor.set_training_mode(True)  # as BC pretraining does: the actor alone
    walks.clear()
    model.policy.set_training_mode(False)
    assert walks == [False, False] and not any(m.training for m in model.actor.modules())
    model.policy.set_training_mode(True)
    assert model.policy.training and all(m.training for m in [*model.actor.modules(), *model.critic.modules()])


def test_one_soft_target_update_moves_every_target_parameter_tau_of_the_way(cartpole_demo):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], tau=0.01, **SMALL)
    model.pretrain_bc(steps=20)
    model.learn(120)  # past learning_starts: an update trains the critic and the actor
    pairs = [(model.critic, model.critic_target), (model.actor, model.actor_target)]
    old = [[p.detach().clone() for p in target.parameters()] for _, target in pairs]
    model.train(gradient_steps=1, batch_size=32)
    for (online, target), before in zip(pairs, old, strict=True):
        for parameter, moved, was in zip(online.parameters(), target.parameters(), before, strict=True):
            th.testing.assert_close(moved, 0.99 * was + 0.01 * parameter.detach(), rtol=0, atol=1e-7)
        assert any(not th.equal(m, w) for m, w in zip(target.parameters(), before, strict=True))


def test_a_state_learner_runs_on_one_torch_thread_unless_told_otherwise(cartpole_demo):
    threads = th.get_num_threads()
    try:
        th.set_num_threads(2)
        KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], **SMALL)
        assert th.get_num_threads() == 1  # the library is as fast as the CLI by default
        KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], torch_threads=2, **SMALL)
        assert th.get_num_threads() == 2
        with pytest.raises(ValueError, match="torch_threads"):
            KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], torch_threads=-1, **SMALL)
    finally:
        th.set_num_threads(threads)


def test_bc_progress_off_a_terminal_is_a_line_every_tenth_and_verbose_logs_the_loss(cartpole_demo, capsys):
    model = KOIDDPG("MlpPolicy", wrapped_cartpole(cartpole_demo), demos=[cartpole_demo], verbose=1, **SMALL)
    model.pretrain_bc(steps=200, progress_bar=True)
    lines = capsys.readouterr().out.splitlines()
    progress = [line for line in lines if line.startswith("BC pretraining: ")]
    assert [line.split()[2] for line in progress] == [f"{k * 20}/200" for k in range(1, 11)]
    assert sum(line.startswith("| bc/") for line in lines) == 2, lines  # SB3's stdout logger, every 100 steps


def test_the_python_learner_is_the_one_the_cli_builds_to_the_bit():
    """KOIDDPG("MlpPolicy", env, demos=...) and `koi-sb3 train`'s learner for the same env: the same settings,
    and the same networks after the same first 200 updates from the same seed."""
    from koi_sb3.demos import Demonstration
    from koi_sb3.runs.config import config_for_protocol
    from koi_sb3.runs.pipeline import build_model, build_training_env, key_states_for, observation_demos

    config = config_for_protocol("paper", task="drawer-close-v3", seed=3, learning_starts=300)
    rng = np.random.default_rng(0)  # a stand-in demo of the 39 values (the OT reward needs no success here)
    demo = Demonstration(rng.uniform(-0.5, 0.5, (61, 39)), rng.uniform(-1, 1, (60, 4)),
                         infos={"success": (np.arange(60) >= 50).astype(float)})
    keys = key_states_for(config, [demo])

    def trained(model):  # each model seeds torch and numpy when it is built: build, then train, one at a time
        model.pretrain_bc(steps=20)
        return model.learn(700)  # 300 seed steps, then an update every 2 steps: 200 updates

    from_cli = trained(build_model(config, build_training_env(config, [demo], keys), [demo], keys))
    env = build_training_env(config, [demo], keys)
    from_python = trained(KOIDDPG("MlpPolicy", env, demos=observation_demos(config, [demo], env.observation_space),
                                  learning_starts=300, seed=3))
    assert from_python.learner_settings == from_cli.learner_settings == config.resolved_learner()
    assert from_python.learner_settings["proposals"] == "calibrated" and from_python.critic_layer_norm
    assert from_cli._n_updates == from_python._n_updates == 200
    for a, b in zip(from_cli.policy.parameters(), from_python.policy.parameters(), strict=True):
        assert th.equal(a, b)
    assert from_cli.proposals.margin == from_python.proposals.margin

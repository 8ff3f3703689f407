import numpy as np
import pytest
from gymnasium import spaces

from koi_sb3.learner.buffers import EpisodeRewardReplayBuffer

BOX = spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
ACTION = spaces.Box(-1, 1, (1,), dtype=np.float32)
GAMMA = 0.9


class EpisodeFeeder:
    """Feeds episodes of given lengths into a buffer, one env per column, keeping ground truth.

    Observation = (transition id, env); next observation = (id + 0.5, env). Rewards written at the
    end of an episode are -(id + 1) / 100, so every transition's true reward is known.
    """

    def __init__(self, buffer, lengths, truncate_every=2):
        self.buffer, self.lengths, self.truncate_every = buffer, lengths, truncate_every
        self.next_id = 0
        self.open = [[] for _ in lengths]
        self.episode_count = [0 for _ in lengths]
        self.truth = {}  # id -> (episode ids, position, terminated)

    def step(self):
        n = len(self.lengths)
        ids = np.arange(self.next_id, self.next_id + n)
        self.next_id += n
        obs = np.stack([ids, np.arange(n)], 1).astype(np.float32)
        dones, infos = np.zeros(n, bool), [{} for _ in range(n)]
        for k in range(n):
            self.open[k].append(int(ids[k]))
            if len(self.open[k]) == self.lengths[k][self.episode_count[k] % len(self.lengths[k])]:
                dones[k] = True
                truncated = self.episode_count[k] % self.truncate_every == 1
                episode = list(self.open[k])
                for position, i in enumerate(episode):
                    self.truth[i] = (episode, position, not truncated)
                infos[k] = {"koi": {"rewards": np.array([-(i + 1) / 100 for i in episode])},
                            "TimeLimit.truncated": truncated}
                self.open[k] = []
                self.episode_count[k] += 1
        self.buffer.add(obs, obs + np.array([0.5, 0], np.float32), np.zeros((n, 1)), np.full(n, np.nan), dones, infos)

    def expected(self, transition_id, n_steps):
        episode, position, terminated = self.truth[transition_id]
        steps = min(n_steps, len(episode) - position)
        ids = episode[position: position + steps]
        ret = sum(GAMMA**i * -(ids[i] + 1) / 100 for i in range(steps))
        done = float(terminated and position + steps == len(episode))
        return ret, GAMMA**steps, done, ids[-1] + 0.5


@pytest.mark.parametrize("n_steps", [1, 3])
def test_samples_only_finished_episodes_with_correct_n_step_returns(n_steps):
    buffer = EpisodeRewardReplayBuffer(23, BOX, ACTION, n_envs=2, n_steps=n_steps, gamma=GAMMA)
    feeder = EpisodeFeeder(buffer, lengths=[[4, 7, 2], [9, 3]])
    checked = 0
    for _ in range(120):  # several wrap-arounds of the 23-row buffer
        feeder.step()
        if buffer.num_ready == 0:
            continue
        batch = buffer.sample(64)
        ids = batch.observations[:, 0].numpy().astype(int)
        for row, i in enumerate(ids):
            assert i in feeder.truth, "sampled a transition whose episode has not finished"
            ret, discount, done, next_id = feeder.expected(i, n_steps)
            assert np.isclose(batch.rewards[row, 0].item(), ret, atol=1e-6)
            assert np.isclose(batch.discounts[row, 0].item(), discount, atol=1e-6)
            assert batch.dones[row, 0].item() == done
            assert batch.next_observations[row, 0].item() == next_id
            checked += 1
    assert checked > 1000
    assert not np.isnan(buffer.rewards[buffer.ready]).any()


def test_pending_slots_are_never_ready():
    buffer = EpisodeRewardReplayBuffer(50, BOX, ACTION, n_envs=2, n_steps=3, gamma=GAMMA)
    feeder = EpisodeFeeder(buffer, lengths=[[5], [12]])
    for _ in range(11):
        feeder.step()
    # env 0 finished two episodes (10 steps); env 1's first episode (11 of 12 steps) is still open
    assert buffer.ready[:10, 0].all() and not buffer.ready[:, 1].any()
    with pytest.raises(RuntimeError, match="no finished episode"):
        EpisodeRewardReplayBuffer(5, BOX, ACTION).sample(1)


def test_episode_longer_than_buffer_is_an_error():
    buffer = EpisodeRewardReplayBuffer(4, BOX, ACTION, n_steps=1)
    feeder = EpisodeFeeder(buffer, lengths=[[10]])
    with pytest.raises(ValueError, match="longer than the buffer"):
        for _ in range(10):
            feeder.step()


def test_missing_info_key_is_named():
    buffer = EpisodeRewardReplayBuffer(4, BOX, ACTION, n_steps=1)
    with pytest.raises(KeyError, match="KOIRewardWrapper"):
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.array([True]), [{}])


def test_learner_side_rewards_and_success_bonus():
    buffer = EpisodeRewardReplayBuffer(10, BOX, ACTION, n_steps=1, info_key=None, success_bonus=5.0)
    for t in range(3):
        done = np.array([t == 2])
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), done,
                   [{"is_success": True} if t == 2 else {}])
    assert buffer.num_ready == 0
    (episode,) = buffer.pop_finished_episodes()
    assert episode.rows.tolist() == [0, 1, 2] and episode.is_success
    buffer.write_episode_rewards(episode, np.array([-1.0, -2.0, -3.0]))
    assert buffer.rewards[:3, 0].tolist() == [4.0, 3.0, 2.0] and buffer.num_ready == 3
    with pytest.raises(ValueError, match="2 rewards for an episode of 3"):
        buffer.write_episode_rewards(episode, np.array([-1.0, -2.0]))


def test_discarded_open_episode_stays_unsampleable():
    buffer = EpisodeRewardReplayBuffer(20, BOX, ACTION, n_steps=1)
    for _ in range(3):
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.array([False]), [{}])
    buffer.discard_open_episodes()
    buffer.add(np.ones((1, 2)), np.ones((1, 2)), np.zeros((1, 1)), np.zeros(1), np.array([True]),
               [{"koi": {"rewards": np.array([-7.0])}}])
    assert buffer.ready[:, 0].tolist()[:4] == [False, False, False, True]
    assert buffer.rewards[3, 0] == -7.0


def test_sampling_is_uniform_over_ready_slots():
    buffer = EpisodeRewardReplayBuffer(100, BOX, ACTION, n_envs=2, n_steps=1)  # 50 rows per env
    feeder = EpisodeFeeder(buffer, lengths=[[6], [35]])
    for _ in range(30):
        feeder.step()
    ready = buffer.ready[:30]
    assert 0 < ready.sum() < ready.size  # env 1's long episode is still open
    np.random.seed(0)  # noqa: NPY002  (SB3 buffers sample from the global generator)
    rows, envs = buffer.sample_slots(60_000)
    assert buffer.ready[rows, envs].all()
    counts = np.bincount(rows * 2 + envs, minlength=100)[np.flatnonzero(buffer.ready.reshape(-1))]
    expected = 60_000 / ready.sum()
    assert np.abs(counts - expected).max() < 5 * np.sqrt(expected)


def test_cached_actions_are_computed_once_per_slot_and_forgotten_when_the_row_is_rewritten():
    buffer = EpisodeRewardReplayBuffer(12, BOX, ACTION, n_envs=2, n_steps=1, gamma=GAMMA)  # 6 rows of 2 envs
    feeder = EpisodeFeeder(buffer, [[3], [2]])
    for _ in range(6):
        feeder.step()
    calls = []

    def first_value(observations):  # a function of the stored observation: its transition id
        calls.append(len(observations))
        return observations[:, :1]

    rows, envs = np.array([0, 1, 1, 5]), np.array([0, 1, 1, 0])
    np.testing.assert_array_equal(buffer.cached_actions(rows, envs, first_value)[:, 0],
                                  buffer.observations[rows, envs, 0])
    assert calls == [4]
    buffer.cached_actions(rows, envs, first_value)
    assert calls == [4], "cached slots must not be computed again"
    feeder.step()  # wraps around: row 0 now holds new transitions
    values = buffer.cached_actions(rows, envs, first_value)
    assert calls == [4, 1] and values[0, 0] == buffer.observations[0, 0, 0] == 12
    buffer.clear_cached_actions()
    buffer.cached_actions(rows, envs, first_value)
    assert calls == [4, 1, 4]


def test_a_buffer_pickled_without_the_action_cache_still_loads():
    import pickle

    buffer = EpisodeRewardReplayBuffer(12, BOX, ACTION, n_envs=2, n_steps=1, gamma=GAMMA)
    feeder = EpisodeFeeder(buffer, [[3], [2]])
    for _ in range(4):
        feeder.step()
    state = dict(buffer.__dict__)
    del state["_cached_actions"], state["_cache_valid"]  # as saved by an earlier version
    old = EpisodeRewardReplayBuffer.__new__(EpisodeRewardReplayBuffer)
    old.__dict__.update(state)
    loaded = pickle.loads(pickle.dumps(old))
    feeder.buffer = loaded
    feeder.step()
    rows, envs = loaded.sample_slots(8)
    np.testing.assert_array_equal(loaded.cached_actions(rows, envs, lambda o: o[:, :1])[:, 0],
                                  loaded.observations[rows, envs, 0])


def _add_scaled_episode(buffer, raw, first_scale):
    """One episode of ``len(raw)`` steps whose wrapper payload carries ``raw`` and its env's own scale."""
    for t, _ in enumerate(raw):
        done = t == len(raw) - 1
        info = {"koi": {"rewards": np.asarray(raw) * first_scale, "raw_rewards": np.asarray(raw),
                        "scale": first_scale}} if done else {}
        obs = np.full((1, 2), t, np.float32)
        buffer.add(obs, obs + 0.5, np.zeros((1, 1), np.float32), np.zeros(1), np.array([done]), [info])


def test_one_scale_per_run_from_its_first_episode():
    buffer = EpisodeRewardReplayBuffer(100, BOX, ACTION, device="cpu", n_steps=1, gamma=GAMMA, info_key="koi")
    for raw in ([-0.5, -0.5], [-2.0, -2.0]):
        _add_scaled_episode(buffer, raw, first_scale=10.0)
    assert buffer.reward_scale == 10.0
    np.testing.assert_allclose(buffer.rewards[:4, 0], [-5.0, -5.0, -20.0, -20.0])

"""Each sequence-matching reward against a hand-computable case and a straightforward implementation of its own."""

import numpy as np
import ot
import pytest

from koi_sb3.ot.families import (
    REWARDS,
    DTWRewarder,
    ORCARewarder,
    PWILRewarder,
    TemporalOTRewarder,
    band_mask,
    make_rewarder,
)
from koi_sb3.ot.rewards import OTRewarder, cosine_cost


def episodes(seed, steps=23, width=19, dim=5):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(steps, dim)), rng.normal(size=(width, dim))


# --- TemporalOT -------------------------------------------------------------------------------------

def reference_band(steps, width, k):
    """The mask built cell by cell: agent step i's demo state is where the stretched diagonal puts it."""
    if steps < width:
        return reference_band(width, steps, k).T
    owner = []
    for j in range(width):
        extra = 1 if j >= width - steps % width and steps % width else 0
        owner += [j] * (steps // width + extra)
    return np.array([[abs(j - owner[i]) <= k for j in range(width)] for i in range(steps)])


def reference_temporal_ot(agent, expert, weights, k, context, reg=0.01, iterations=100):
    steps, width = len(agent), len(expert)
    cost = np.zeros((steps, width))
    for i in range(steps):
        for j in range(width):
            cost[i, j] = np.mean([cosine_cost(agent[[min(i + c, steps - 1)]], expert[[min(j + c, width - 1)]])[0, 0]
                                  for c in range(context)])
    masked = np.where(reference_band(steps, width, k), cost, np.inf)
    plan = ot.sinkhorn(np.full(steps, 1 / steps), weights, masked, reg, numItermax=iterations, stopThr=1e-9)
    return -(plan * cost).sum(axis=1), plan


@pytest.mark.parametrize(("steps", "width"), [(23, 19), (19, 23), (20, 20), (40, 7)])
def test_band_mask_is_the_stretched_diagonal(steps, width):
    mask = band_mask(steps, width, 3)
    assert np.array_equal(mask, reference_band(steps, width, 3))
    assert mask.any(axis=0).all() and mask.any(axis=1).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("marginal", ["uniform", "koi"])
def test_temporal_ot_equals_a_loop_of_pot_on_the_masked_kernel(seed, marginal):
    agent, expert = episodes(seed)
    weights = np.full(len(expert), 1 / len(expert))
    if marginal == "koi":
        weights = np.random.default_rng(seed).dirichlet(np.ones(len(expert)) * 2)
    rewards, plan = reference_temporal_ot(agent, expert, weights, k=4, context=3)
    match = TemporalOTRewarder([expert], [weights], mask_k=4, context=3)(agent)
    np.testing.assert_allclose(match.rewards, rewards, atol=1e-8, rtol=0)
    np.testing.assert_allclose(match.result.plan, plan, atol=1e-10, rtol=0)


def test_temporal_ot_with_a_wide_band_and_no_context_is_ot():
    agent, expert = episodes(3)
    wide = TemporalOTRewarder([expert], mask_k=100, context=1)(agent)
    np.testing.assert_allclose(wide.rewards, OTRewarder([expert])(agent).rewards, atol=1e-12)


# --- DTW ---------------------------------------------------------------------------------------------

def reference_dtw(cost):
    steps, width = cost.shape
    total = np.full((steps + 1, width + 1), np.inf)
    total[0, 0] = 0
    for i in range(1, steps + 1):
        for j in range(1, width + 1):
            total[i, j] = cost[i - 1, j - 1] + min(total[i - 1, j - 1], total[i - 1, j], total[i, j - 1])
    path, i, j = [], steps, width
    while (i, j) != (0, 0):
        path.append((i - 1, j - 1))
        moves = [(total[i - 1, j - 1], (i - 1, j - 1)), (total[i - 1, j], (i - 1, j)), (total[i, j - 1], (i, j - 1))]
        i, j = min(moves, key=lambda m: m[0])[1]  # the first of equal costs: diagonal, up, left
    assignment = np.zeros_like(cost)
    for a, b in path:
        assignment[a, b] = 1
    assignment /= assignment.sum(axis=1, keepdims=True)
    return -(assignment * cost).sum(axis=1), total[steps, width]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dtw_equals_the_textbook_recursion(seed):
    agent, expert = episodes(seed)
    rewards, _ = reference_dtw(cosine_cost(agent, expert))
    np.testing.assert_allclose(DTWRewarder([expert])(agent).rewards, rewards, atol=1e-12, rtol=0)


def test_dtw_by_hand():
    """Agent [a, a, b, c] against demo [a, b, c]: the path pairs both a's with a; every cost is 0."""
    demo = np.eye(3)
    match = DTWRewarder([demo])(demo[[0, 0, 1, 2]])
    assert np.allclose(match.rewards, 0)
    slow = DTWRewarder([demo])(demo[[0, 2, 2, 2]])  # skips b: one agent step must pair with b (cost 1)
    assert np.isclose(slow.rewards.sum(), -1.0)


# --- ORCA --------------------------------------------------------------------------------------------

def reference_orca(cost, tau):
    p = np.exp(-cost / tau)
    steps, width = cost.shape
    covered = np.zeros((steps, width))
    for i in range(steps):
        for j in range(width):
            previous_step = covered[i - 1, j] if i > 0 else 0.0
            previous_state = covered[i, j - 1] if j > 0 else 1.0
            if j == width - 1 and width > 1:
                covered[i, j] = previous_state * p[i, j]
            elif j == 0:
                covered[i, j] = max(previous_step, p[i, j])
            elif i == 0:
                covered[i, j] = previous_state * p[i, j]
            else:
                covered[i, j] = max(previous_step, previous_state * p[i, j])
    return covered[:, -1]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("tau", [1.0, 0.3])
def test_orca_equals_the_coverage_recursion(seed, tau):
    agent, expert = episodes(seed, steps=15, width=9)
    expected = reference_orca(cosine_cost(agent, expert), tau)
    np.testing.assert_allclose(ORCARewarder([expert], tau=tau)(agent).rewards, expected, atol=1e-12, rtol=1e-10)


def test_orca_by_hand():
    """Demo [a, b, c]; agent [a, b, c, c]: covering c needs a then b first, each match costs exp(-cost)."""
    demo = np.eye(3)
    e = np.exp(-1.0)  # cosine cost 1 between different unit vectors
    expected = [e * e, e, 1.0, 1.0]  # step 0 covers a only; step 1 a and b; step 2 on every state in order
    np.testing.assert_allclose(ORCARewarder([demo])(demo[[0, 1, 2, 2]]).rewards, expected, atol=1e-12)
    out_of_order = ORCARewarder([demo])(demo[[2, 1, 0, 0]]).rewards
    assert out_of_order.max() < e  # reaching c first is not covering the demo


# --- PWIL --------------------------------------------------------------------------------------------

def reference_pwil(agent, expert, weights, alpha, beta):
    steps, dim = agent.shape
    remaining = list(weights)
    rewards = []
    for state in agent:
        mass, cost = 1 / steps, 0.0
        distances = [np.linalg.norm(state - e) for e in expert]
        for j in sorted(range(len(expert)), key=lambda j: distances[j]):
            if mass <= 0:
                break
            moved = min(mass, remaining[j])
            cost += moved * distances[j]
            remaining[j] -= moved
            mass -= moved
        rewards.append(alpha * np.exp(-beta * steps / np.sqrt(dim) * cost))
    return np.array(rewards)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("steps", "width"), [(23, 19), (12, 30)])
def test_pwil_equals_the_greedy_coupling(seed, steps, width):
    agent, expert = episodes(seed, steps, width)
    weights = np.random.default_rng(seed).dirichlet(np.ones(width))
    expected = reference_pwil(agent, expert, weights, 5.0, 5.0)
    np.testing.assert_allclose(PWILRewarder([expert], [weights])(agent).rewards, expected, atol=1e-10, rtol=1e-9)


def test_pwil_by_hand():
    """Demo states 0 and 1 (one dimension, weight 1/2 each); the agent at 0 twice. Step 0 moves its mass 1/2 to
    state 0 for free; step 1 finds state 0 used up and moves its 1/2 a distance of 1: c = 1/2, T = 2, d = 1."""
    demo = np.array([[0.0], [1.0]])
    match = PWILRewarder([demo], alpha=1.0, beta=1.0)(np.array([[0.0], [0.0]]))
    np.testing.assert_allclose(match.rewards, [1.0, np.exp(-2 * 0.5)], atol=1e-12)


# --- one interface -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(REWARDS))
def test_every_family_picks_the_demo_it_matches_best(name):
    rng = np.random.default_rng(0)
    demos = [rng.normal(size=(18, 4)), rng.normal(size=(21, 4))]
    match = make_rewarder(name, demos)(demos[1] + 0.001)
    assert match.demo_index == 1 and match.rewards.shape == (21,)
    assert match.summed_rewards.argmax() == 1 and match.result.plan.shape == (21, 21)


def test_unknown_family_and_parameter_are_named():
    demo = np.zeros((3, 2)) + 1
    with pytest.raises(ValueError, match="unknown reward 'sdtw': choose one of ot, temporal-ot, dtw, orca, pwil"):
        make_rewarder("sdtw", [demo])
    with pytest.raises(ValueError, match="reward 'dtw' takes the parameters none, got mask_k"):
        make_rewarder("dtw", [demo], mask_k=3)
    with pytest.raises(ValueError, match="'orca' takes the parameters tau, got beta"):
        make_rewarder("orca", [demo], beta=1)


# --- end to end --------------------------------------------------------------------------------------

FAMILIES = ["temporal-ot", "dtw", "orca", "pwil"]
TINY = ["--set", "learning_starts=100", "--set", "batch_size=32", "--bc-steps", "20", "--eval-every", "200",
        "--eval-episodes", "1"]


@pytest.mark.parametrize("name", FAMILIES)
def test_train_with_each_family_on_meta_world(name, demo_file, tmp_path):
    from clitools import invoke

    run = tmp_path / "run"
    result = invoke("train", "--task", "drawer-open-v3", "--demos", demo_file, "--reward", name, "--steps", 200,
                    "--out", run, "--set", "max_episode_steps=60", *TINY)
    assert result.exit_code == 0, result.output
    import json

    assert json.loads((run / "config.json").read_text())["reward"] == name


@pytest.mark.parametrize("name", FAMILIES)
def test_the_training_env_hands_the_learner_the_familys_rewards(name, demo_file):
    """One episode of the env `train` builds: info["koi"] holds the family's rewards of the episode's features."""
    from koi_sb3.demos import load_demos
    from koi_sb3.runs.config import TrainConfig
    from koi_sb3.runs.pipeline import build_reward_env, key_states_for

    config = TrainConfig(task="drawer-open-v3", reward=name, max_episode_steps=30)
    demos = load_demos(demo_file)
    keys = key_states_for(config, demos)
    env = build_reward_env(config, demos, keys)
    env.reset(seed=0)
    reached, done, info = [], False, {}
    while not done:
        observation, _, terminated, truncated, info = env.step(env.action_space.sample())
        reached.append(observation)
        done = terminated or truncated
    features = env.featurizer
    weights = [k.weights for k in keys] if name in ("temporal-ot", "pwil") else None
    expected = make_rewarder(name, [features(d.observations) for d in demos], weights)(features(np.array(reached)))
    np.testing.assert_allclose(info["koi"]["raw_rewards"], expected.rewards, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("name", FAMILIES)
def test_train_with_each_family_on_a_gymnasium_env(name, tmp_path):
    from clitools import invoke

    demos = tmp_path / "demos"
    result = invoke("collect", "--env", "Pendulum-v1", "--policy", "envs:pendulum_controller", "--episodes", 2,
                    "--max-episode-steps", 50, "--out", demos)
    assert result.exit_code == 0, result.output
    result = invoke("train", "--env", "Pendulum-v1", "--demos", demos / "demos.npz", "--reward", name, "--steps", 200,
                    "--semantic", "uniform", "--set", "max_episode_steps=50", "--out", tmp_path / "run", *TINY)
    assert result.exit_code == 0 and "final evaluation" in result.output, result.output


def test_a_bad_reward_is_named_before_anything_runs(demo_file, tmp_path):
    from clitools import invoke

    result = invoke("train", "--demos", demo_file, "--reward", "soft-dtw", "--out", tmp_path / "run")
    assert result.exit_code == 2 and "unknown reward 'soft-dtw': choose one of ot, temporal-ot" in result.output
    result = invoke("train", "--demos", demo_file, "--reward", "dtw", "--set", 'reward_kwargs={"tau": 2}',
                    "--out", tmp_path / "run")
    assert result.exit_code == 2 and "reward 'dtw' takes the parameters none, got tau" in result.output
    assert not (tmp_path / "run").exists()

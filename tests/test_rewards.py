import numpy as np
import ot
import pytest

from koi_sb3.ot.rewards import OTRewarder, RewardScaler, best_demo_rewards, cosine_cost, ot_rewards


def test_plan_marginals_equal_the_weights_when_converged():
    rng = np.random.default_rng(0)
    agent, expert = rng.normal(size=(30, 5)), rng.normal(size=(40, 5))
    weights = rng.uniform(0.5, 1.5, size=40)
    weights /= weights.sum()
    result = ot_rewards(agent, expert, weights, reg=0.1, max_iter=5000)
    np.testing.assert_allclose(result.plan.sum(axis=1), 1 / 30, atol=1e-9)
    np.testing.assert_allclose(result.plan.sum(axis=0), weights, atol=1e-8)
    assert result.marginal_error < 1e-7


def test_agent_marginal_is_exact_and_error_reported_at_public_settings():
    rng = np.random.default_rng(1)
    result = ot_rewards(rng.normal(size=(150, 39)), rng.normal(size=(100, 39)))
    np.testing.assert_allclose(result.plan.sum(axis=1), 1 / 150, atol=1e-12)
    assert np.isclose(result.marginal_error, np.abs(result.plan.sum(axis=0) - 1 / 100).sum())


def test_matches_pot_reference_exactly():
    rng = np.random.default_rng(2)
    agent, expert = rng.normal(size=(25, 6)), rng.normal(size=(35, 6))
    weights = rng.dirichlet(np.ones(35))
    result = ot_rewards(agent, expert, weights)
    cost = 1 - (agent / np.linalg.norm(agent, axis=1, keepdims=True)) @ (
        expert / np.linalg.norm(expert, axis=1, keepdims=True)).T
    plan = ot.sinkhorn(np.full(25, 1 / 25), weights, cost, 0.01, numItermax=100)
    np.testing.assert_allclose(result.rewards, -(plan * cost).sum(axis=1), atol=1e-10)


def test_rewards_are_non_positive_and_total_cost_consistent():
    rng = np.random.default_rng(3)
    result = ot_rewards(rng.normal(size=(20, 4)), rng.normal(size=(20, 4)))
    assert (result.rewards <= 0).all()
    assert np.isclose(result.total_cost, -result.rewards.sum())
    assert ((result.cost >= 0) & (result.cost <= 2)).all()


def test_copy_of_demo_scores_higher_than_perturbed_episode():
    rng = np.random.default_rng(4)
    expert = np.cumsum(rng.normal(size=(50, 3)), axis=0)
    perturbed = expert + rng.normal(scale=2.0, size=expert.shape)
    assert ot_rewards(expert, expert).rewards.sum() > ot_rewards(perturbed, expert).rewards.sum()


def test_one_step_episode_is_defined():
    expert = np.eye(4)
    result = ot_rewards(expert[:1], expert)
    assert result.rewards.shape == (1,) and np.isfinite(result.rewards).all()


def test_zero_norm_rows_have_distance_one():
    cost = cosine_cost(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 0, 0]]))
    np.testing.assert_array_equal(cost, np.ones((2, 2)))
    assert np.isfinite(ot_rewards(np.zeros((3, 3)), np.eye(3)).rewards).all()


@pytest.mark.parametrize(
    ("agent", "expert", "message"),
    [
        (np.array([[np.nan, 1.0]]), np.ones((2, 2)), "`agent` holds a NaN or inf"),
        (np.ones((2, 2)), np.array([[np.inf, 1.0]]), "`expert` holds a NaN or inf"),
        (np.ones((2, 3)), np.ones((2, 2)), "featurized the same way"),
        (np.ones((0, 2)), np.ones((2, 2)), "at least one step"),
        (np.ones(3), np.ones((2, 3)), "2-D array"),
    ],
)
def test_bad_features_are_named(agent, expert, message):
    with pytest.raises(ValueError, match=message):
        ot_rewards(agent, expert)


@pytest.mark.parametrize(
    ("weights", "message"),
    [(np.ones(3) / 3, r"shape \(4,\)"), (np.array([0.5, 0.5, 0.5, -0.5]), "non-negative"),
     (np.ones(4), "sum to 1")],
)
def test_bad_weights_are_named(weights, message):
    with pytest.raises(ValueError, match=message):
        ot_rewards(np.eye(4), np.eye(4), weights)


def test_bad_solver_settings():
    with pytest.raises(ValueError, match="reg"):
        ot_rewards(np.eye(2), np.eye(2), reg=0)
    with pytest.raises(ValueError, match="max_iter"):
        ot_rewards(np.eye(2), np.eye(2), max_iter=0)


def test_best_demo_keeps_highest_summed_reward():
    rng = np.random.default_rng(5)
    demos = [rng.normal(size=(30, 4)) for _ in range(3)]
    match = best_demo_rewards(demos[2] + 0.01, demos)
    assert match.demo_index == 2
    assert match.summed_rewards.argmax() == 2
    np.testing.assert_allclose(match.rewards, ot_rewards(demos[2] + 0.01, demos[2]).rewards)


def test_rewarder_prepared_once_gives_the_one_shot_rewards():
    rng = np.random.default_rng(4)
    demos = [rng.normal(size=(n, 6)) for n in (30, 25)]
    weights = [rng.dirichlet(np.ones(n)) for n in (30, 25)]
    rewarder = OTRewarder(demos, weights)
    for _ in range(3):
        agent = rng.normal(size=(40, 6))
        one_shot = best_demo_rewards(agent, demos, weights)
        np.testing.assert_array_equal(rewarder(agent).summed_rewards, one_shot.summed_rewards)
    with pytest.raises(ValueError, match=r"`experts\[1\]` has 5 features per step but `experts\[0\]` has 6"):
        OTRewarder([demos[0], rng.normal(size=(4, 5))])
    with pytest.raises(ValueError, match="`agent` has 5 features per step but `expert` has 6"):
        rewarder(rng.normal(size=(4, 5)))


def test_best_demo_errors():
    with pytest.raises(ValueError, match="at least one demonstration"):
        best_demo_rewards(np.eye(2), [])
    with pytest.raises(ValueError, match="expert weight arrays"):
        best_demo_rewards(np.eye(2), [np.eye(2)], [None, None])


def test_reward_scaler_fixes_scale_after_first_episode():
    scaler = RewardScaler(target=10.0)
    first = scaler(np.array([-1.0, -3.0]))
    assert np.isclose(first.sum(), -10.0)
    assert scaler.scale == 2.5
    np.testing.assert_allclose(scaler(np.array([-2.0])), [-5.0])
    assert RewardScaler(fixed_scale=3.0)(np.array([-1.0]))[0] == -3.0
    with pytest.raises(ValueError, match="fixed_scale"):
        RewardScaler(fixed_scale=-1.0)


@pytest.mark.parametrize("lengths", [(40,), (40, 40, 40, 40, 40), (30, 55, 41), (20, 21)])
def test_several_demos_match_a_loop_of_pot_calls(lengths):
    rng = np.random.default_rng(sum(lengths))
    agent = rng.normal(size=(60, 8))
    experts = [agent[rng.integers(0, 60, n)] + rng.normal(scale=0.5, size=(n, 8)) for n in lengths]
    weights = [rng.dirichlet(np.ones(n)) for n in lengths]
    match = best_demo_rewards(agent, experts, weights)
    loop = [ot_rewards(agent, e, w) for e, w in zip(experts, weights, strict=True)]
    np.testing.assert_allclose(match.summed_rewards, [r.rewards.sum() for r in loop], atol=1e-8, rtol=0)
    best = int(np.argmax([r.rewards.sum() for r in loop]))
    assert match.demo_index == best
    np.testing.assert_allclose(match.rewards, loop[best].rewards, atol=1e-8, rtol=0)
    np.testing.assert_allclose(match.result.plan, loop[best].plan, atol=1e-10, rtol=0)
    assert match.result.marginal_error == pytest.approx(loop[best].marginal_error, abs=1e-8)


def test_long_episode_matches_pot():
    rng = np.random.default_rng(8)
    agent, expert = rng.normal(size=(300, 39)), rng.normal(size=(120, 39))
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(cosine_cost(agent, expert), np.clip(1 - unit(agent) @ unit(expert).T, 0, 2), atol=1e-12)
    plan = ot.sinkhorn(np.full(300, 1 / 300), np.full(120, 1 / 120), cosine_cost(agent, expert), 0.01, numItermax=100)
    np.testing.assert_allclose(best_demo_rewards(agent, [expert]).result.plan, plan, atol=1e-10, rtol=0)


def test_kernels_split_into_cache_sized_chunks_give_the_same_rewards(monkeypatch):
    import koi_sb3.ot.rewards as rewards_module

    rng = np.random.default_rng(3)
    agent = rng.normal(size=(30, 5))
    experts = [rng.normal(size=(n, 5)) for n in (20, 25, 18, 25)]
    whole = best_demo_rewards(agent, experts)
    monkeypatch.setattr(rewards_module, "_CACHE_BYTES", 30 * 25 * 8 * 2)  # two problems per chunk
    halves = best_demo_rewards(agent, experts)
    monkeypatch.setattr(rewards_module, "_CACHE_BYTES", 1)  # one problem per chunk
    singles = best_demo_rewards(agent, experts)
    for split in (halves, singles):
        np.testing.assert_allclose(split.summed_rewards, whole.summed_rewards, atol=1e-14, rtol=0)
        np.testing.assert_allclose(split.result.plan, whole.result.plan, atol=1e-14, rtol=0)


def test_batch_stops_each_problem_like_pot():
    # One easy problem (converges and stops early) next to a hard one (runs all iterations).
    rng = np.random.default_rng(9)
    agent = rng.normal(size=(10, 3))
    easy, hard = agent.copy(), rng.normal(size=(50, 3))
    match = best_demo_rewards(agent, [easy, hard], reg=0.5, max_iter=1000)
    for k, expert in enumerate((easy, hard)):
        np.testing.assert_allclose(match.summed_rewards[k],
                                   ot_rewards(agent, expert, reg=0.5, max_iter=1000).rewards.sum(), atol=1e-10)


@pytest.mark.parametrize("reg", [2e-3, 1e-4])
def test_numerical_trouble_is_handled_like_pot(reg):
    # Tiny regularisation: kernels underflow or scalings overflow, and POT falls back to the
    # previous iterate; the batched solver must land on the same plans.
    import warnings

    rng = np.random.default_rng(11)
    agent = rng.normal(size=(12, 3))
    experts = [rng.normal(size=(9, 3)), rng.normal(size=(14, 3))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        match = best_demo_rewards(agent, experts, reg=reg)
        loop = [ot_rewards(agent, e, reg=reg) for e in experts]
    np.testing.assert_allclose(match.summed_rewards, [r.rewards.sum() for r in loop], atol=1e-8, rtol=0)

import json

import numpy as np
import pytest

from koi_sb3.demos import Demonstration
from koi_sb3.keystates import (
    InfoFlagSemantic,
    ManualSemantic,
    MarginalParameters,
    UniformSemantic,
    UVDSemantic,
    compute_key_states,
    flow_magnitudes,
    key_states_path,
    koi_weights,
    load_key_states,
    motion_key_states,
    save_key_states,
    state_change_magnitudes,
    uniform_motion_key_states,
    validate_key_states,
)


def moving_square(num_frames=20, jump_at=9, size=48):
    """A square drifting one pixel a frame that jumps 10 pixels at state `jump_at`."""
    frames = np.zeros((num_frames, size, size, 3), dtype=np.uint8)
    x = 5
    for t in range(num_frames):
        x += 10 if t == jump_at else (1 if t > 0 else 0)
        frames[t, 16:28, x: x + 8] = 255
    return frames


# ---- marginal ---------------------------------------------------------------

@pytest.mark.parametrize("preset", ["public-code", "paper"])
def test_marginal_sums_to_one_and_peaks_at_key_states(preset):
    weights = koi_weights(120, semantic=(40, 100), motion=(20, 70), preset=preset)
    assert np.isclose(weights.sum(), 1.0) and (weights >= 0).all()
    assert weights.argmax() == 100  # the goal has the largest amplitude
    for key in (40, 100):
        assert weights[key] > weights[key - 8] and weights[key] > weights[key + 8 if key + 8 < 120 else key - 9]
    # the semantic key state outweighs the motion key state
    assert weights[40] > weights[20]


def test_presets_differ_as_documented():
    public = koi_weights(200, semantic=(100,), preset="public-code")
    paper = koi_weights(200, semantic=(100,), preset="paper")
    # public code: uniform floor keeps far states at about 1/N; paper: no floor.
    assert public[0] > 0.5 / 200 and paper[0] < 1e-10
    # public code reads 10 as a variance: narrower peak (std ~3.2) than the paper's std 10.
    def width(w):
        return int((w > (w.max() + w.min()) / 2).sum())
    assert width(public) < width(paper)


def test_empty_semantic_gives_uniform():
    np.testing.assert_allclose(koi_weights(10, semantic=()), np.full(10, 0.1))


def test_marginal_overrides_and_errors():
    heavier = koi_weights(50, semantic=(20, 49), goal_amplitude=2.0)
    assert heavier[49] > koi_weights(50, semantic=(20, 49))[49]
    with pytest.raises(ValueError, match="unknown marginal preset"):
        koi_weights(10, (5,), preset="nope")
    with pytest.raises(ValueError, match="spreads must be > 0"):
        koi_weights(10, (5,), preset=MarginalParameters(semantic_spread=0))
    with pytest.raises(ValueError, match="n"):
        koi_weights(0, ())


@pytest.mark.parametrize(
    ("indices", "message"),
    [((3, 3), "strictly increasing"), ((5, 2), "strictly increasing"), ((0, 10), "0-based"), ((-1,), "0-based"),
     ((1.5,), "integers")],
)
def test_validation_names_the_problem(indices, message):
    with pytest.raises(ValueError, match=message):
        validate_key_states(indices, num_states=10)


# ---- motion -----------------------------------------------------------------

def test_flow_key_state_lands_on_the_jump():
    frames = moving_square(jump_at=9)
    magnitudes = flow_magnitudes(frames)
    assert magnitudes.shape == (20,) and magnitudes[0] == 0
    assert magnitudes.argmax() == 9
    motion = motion_key_states(magnitudes, semantic=(15, 19))
    assert len(motion) == 2 and motion[0] == 9 and 15 < motion[1] < 19


def test_motion_key_states_one_per_interval_strictly_inside():
    magnitudes = np.array([0, 1, 5, 1, 9, 1, 1, 7, 1, 1.0])
    assert motion_key_states(magnitudes, semantic=(4, 9)) == (2, 7)  # 4 itself is excluded
    assert motion_key_states(magnitudes, semantic=(1, 2, 9)) == (4,)  # empty intervals get none


def test_state_change_and_uniform_motion():
    obs = np.array([[0.0], [0.1], [0.2], [3.0], [3.1]])
    assert motion_key_states(state_change_magnitudes(obs), semantic=(4,)) == (3,)
    assert uniform_motion_key_states(21, semantic=(10, 20), every=5) == (5, 15)
    with pytest.raises(ValueError, match="every"):
        uniform_motion_key_states(21, (10,), every=0)


def test_flow_needs_two_frames():
    with pytest.raises(ValueError, match="at least 2 frames"):
        flow_magnitudes(np.zeros((1, 8, 8, 3), np.uint8))


# ---- semantic sources -------------------------------------------------------

def demo_with(num_states=41, **infos):
    obs = np.cumsum(np.ones((num_states, 2)), axis=0)
    return Demonstration(obs, np.zeros((num_states - 1, 1)), infos=infos)


def test_info_flags_map_to_the_state_they_came_with():
    grasp = np.zeros(40)
    grasp[12:] = 1
    success = np.zeros(40)
    success[30:] = 1
    demo = demo_with(grasp_success=grasp, success=success)
    assert InfoFlagSemantic(("grasp_success", "success"))(demo) == (13, 31)
    with pytest.raises(ValueError, match="'missing' is not recorded"):
        InfoFlagSemantic(("missing",))(demo)
    with pytest.raises(ValueError, match="never turns true"):
        InfoFlagSemantic(("grasp_success",))(demo_with(grasp_success=np.zeros(40)))
    with pytest.raises(ValueError, match="strictly increasing"):
        InfoFlagSemantic(("success", "grasp_success"))(demo)


def test_manual_and_uniform_sources():
    demo = demo_with()
    assert ManualSemantic((5, 40))(demo) == (5, 40)
    with pytest.raises(ValueError, match="0-based"):
        ManualSemantic((5, 41))(demo)
    assert UniformSemantic(every=10)(demo) == (10, 20, 30, 40)
    assert UniformSemantic(every=10).describe() == {"source": "uniform", "every": 10}


def test_uvd_finds_the_corner_of_a_two_phase_path():
    # Reach out to (30, 0) (away from the final goal), then come back to (0, 5): the turn at
    # state 30 is a subgoal, since the distance to the goal grows until then.
    out = np.stack([np.arange(31.0), np.zeros(31)], 1)
    back = np.linspace([30.0, 0.0], [0.0, 5.0], 31)[1:]
    path = np.concatenate([out, back])
    demo = Demonstration(path, np.zeros((60, 1)))
    keys = UVDSemantic(min_interval=5, tolerance=0.0)(demo)
    assert keys[-1] == 60
    assert any(abs(k - 30) <= 2 for k in keys[:-1])


# ---- record -----------------------------------------------------------------

def test_compute_save_load_round_trip(tmp_path):
    frames = moving_square(num_frames=41, jump_at=9)
    demo = Demonstration(np.cumsum(np.ones((41, 2)), axis=0), np.zeros((40, 1)), frames=frames)
    keys = compute_key_states(demo, ManualSemantic((20, 40)), motion="flow")
    assert keys.motion[0] == 9
    assert keys.motion_source["farneback"]["winsize"] == 5
    path = key_states_path(tmp_path / "demos.npz")
    assert path.name == "demos.keystates.json"
    save_key_states(path, [keys])
    payload = json.loads(path.read_text())
    assert payload["index_base"] == 0 and payload["demos"][0]["semantic_source"]["source"] == "manual"
    loaded = load_key_states(path, [demo])[0]
    assert loaded.semantic == keys.semantic and loaded.motion == keys.motion
    np.testing.assert_allclose(loaded.weights, keys.weights)


def test_compute_errors_and_uniform_rot():
    demo = demo_with()
    with pytest.raises(ValueError, match="needs rendered frames"):
        compute_key_states(demo, ManualSemantic((40,)), motion="flow")
    with pytest.raises(ValueError, match="unknown motion source"):
        compute_key_states(demo, ManualSemantic((40,)), motion="optical")  # type: ignore[arg-type]
    rot = compute_key_states(demo, None)
    np.testing.assert_allclose(rot.weights, 1 / 41)


def test_load_rejects_a_mismatched_demo(tmp_path):
    keys = compute_key_states(demo_with(), ManualSemantic((40,)), motion="none")
    save_key_states(tmp_path / "k.json", [keys])
    with pytest.raises(ValueError, match="demo has 21 states"):
        load_key_states(tmp_path / "k.json", [demo_with(num_states=21)])
    with pytest.raises(FileNotFoundError, match="koi-sb3 keystates"):
        load_key_states(tmp_path / "none.json")


def test_the_paper_amplitudes_are_pinned():
    from koi_sb3.keystates.marginal import PRESETS

    for preset in PRESETS.values():
        assert (preset.semantic_amplitude, preset.goal_amplitude, preset.motion_amplitude) == (0.15, 0.35, 0.05)
    # And they are what koi_weights uses: the public-code mixture at its peaks, by hand.
    n, variance = 200, 10.0
    weights = koi_weights(n, semantic=(50, 150), motion=(100,))
    peak = 1 / np.sqrt(2 * np.pi * variance)
    unnormalised = np.array([1 / n + 0.15 * peak, 1 / n + 0.35 * peak])
    assert weights[[50, 150]] / weights[[50, 150]].sum() == pytest.approx(unnormalised / unnormalised.sum(), rel=1e-3)


@pytest.mark.parametrize(("change", "message"), [
    ({"index_base": 1}, "index_base must be 0"),
    ({"weights": "negative"}, "finite and >= 0"),
    ({"weights": "nan"}, "finite and >= 0"),
    ({"weights": "null"}, "only numbers"),
    ({"weights": "sum155"}, "must sum to 1"),
    ({"weights": "short"}, "entries but the demo has"),
])
def test_load_key_states_checks_index_base_and_weights(tmp_path, change, message):
    from koi_sb3.keystates import KeyStates, load_key_states, save_key_states

    demo = Demonstration(np.cumsum(np.ones((21, 2)), axis=0), np.zeros((20, 1)))
    path = tmp_path / "keys.json"
    save_key_states(path, [KeyStates(semantic=(10, 20), motion=(), weights=koi_weights(21, (10, 20)))])
    payload = json.loads(path.read_text())
    weights = payload["demos"][0]["weights"]
    if "index_base" in change:
        payload["index_base"] = change["index_base"]
    else:
        weights = {"negative": [-w for w in weights], "nan": [float("nan"), *weights[1:]],
                   "null": [None, *weights[1:]], "sum155": [155 * w for w in weights],
                   "short": list(np.asarray(weights[:-1]) / sum(weights[:-1]))}[change["weights"]]
        payload["demos"][0]["weights"] = weights
    path.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match=message) as raised:
        load_key_states(path, [demo])
    assert str(path) in str(raised.value)

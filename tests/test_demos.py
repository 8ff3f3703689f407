import numpy as np
import pytest

from koi_sb3.demos import Demonstration, load_demos, save_demos


def test_round_trip_without_pickle(tmp_path):
    rng = np.random.default_rng(0)
    demos = [
        Demonstration(rng.normal(size=(6, 3)), rng.normal(size=(5, 2)),
                      frames=rng.integers(0, 255, size=(6, 8, 8, 3), dtype=np.uint8),
                      infos={"success": np.array([0, 0, 0, 1, 1.0])}),
        Demonstration(rng.normal(size=(4, 3)), rng.normal(size=(3, 2))),
    ]
    path = tmp_path / "demos.npz"
    save_demos(path, demos)
    with np.load(path, allow_pickle=False) as data:
        assert all(data[name].dtype != object for name in data.files)
    loaded = load_demos(path)
    assert len(loaded) == 2
    np.testing.assert_array_equal(loaded[0].frames, demos[0].frames)
    np.testing.assert_array_equal(loaded[0].infos["success"], demos[0].infos["success"])
    assert loaded[1].frames is None and loaded[1].num_steps == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"observations": np.zeros((3, 2)), "actions": np.zeros((3, 1))}, "one more row"),
        ({"observations": np.zeros(3), "actions": np.zeros((2, 1))}, r"\(N \+ 1, d\)"),
        ({"observations": np.zeros((3, 2)), "actions": np.zeros((2, 1)),
          "frames": np.zeros((2, 4, 4, 3), np.uint8)}, "frames"),
        ({"observations": np.zeros((3, 2)), "actions": np.zeros((2, 1)),
          "frames": np.zeros((3, 4, 4, 3))}, "uint8"),
        ({"observations": np.zeros((3, 2)), "actions": np.zeros((2, 1)),
          "infos": {"success": np.zeros(3)}}, "info `success`"),
    ],
)
def test_bad_demos_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Demonstration(**kwargs)


def test_failed_save_leaves_no_file(tmp_path):
    path = tmp_path / "demos.npz"
    with pytest.raises(ValueError, match="empty"):
        save_demos(path, [])
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_demos(tmp_path / "missing" / "demos.npz", [Demonstration(np.zeros((2, 1)), np.zeros((1, 1)))])


def test_failed_write_keeps_old_file(tmp_path):
    path = tmp_path / "demos.npz"
    demo = Demonstration(np.zeros((2, 1)), np.zeros((1, 1)))
    save_demos(path, [demo])
    before = path.read_bytes()

    bad = Demonstration(np.zeros((2, 1)), np.zeros((1, 1)), infos={"x": np.array([object()])})
    with pytest.raises(ValueError, match="without pickle"):
        save_demos(path, [bad])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.npz"]


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_demos(tmp_path / "nope.npz")
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="not a koi-sb3 demo file"):
        load_demos(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="expected format"):
        load_demos(tmp_path / "other.npz")


@pytest.mark.parametrize("field", ["observations", "actions"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_demos_are_rejected_with_the_first_bad_entry(tmp_path, field, bad):
    observations, actions = np.zeros((6, 3)), np.zeros((5, 2))
    target = observations if field == "observations" else actions
    target[3, 1] = bad
    with pytest.raises(ValueError, match=f"`{field}` must be finite: row 3, column 1"):
        Demonstration(observations, actions)
    # The same file written by someone else (np.savez, not save_demos) fails to load, naming the file.
    path = tmp_path / "bad.npz"
    np.savez(path, format=np.array("koi-sb3-demos/1"), num_demos=np.array(1),
             **{"demo0/observations": observations, "demo0/actions": actions})
    with pytest.raises(ValueError, match=f"{path}: demo 0 is not valid: `{field}` must be finite"):
        load_demos(path)

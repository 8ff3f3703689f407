"""Property tests: the demo and key-state loaders either load a file or raise their own error naming it."""

import io
import json
import zipfile

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from koi_sb3.demos import Demonstration, load_demos, save_demos
from koi_sb3.keystates import KeyStates, koi_weights, load_key_states, save_key_states

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def valid_demo_bytes(tmp_path) -> bytes:
    path = tmp_path / "valid.npz"
    save_demos(path, [Demonstration(np.zeros((4, 2)), np.zeros((3, 1)), infos={"success": np.ones(3)})])
    return path.read_bytes()


def loads_or_names_the_file(loader, path, *args):
    try:
        loader(path, *args)
    except (ValueError, FileNotFoundError) as error:
        assert str(path) in str(error), f"{type(error).__name__} does not name the file: {error}"


@SETTINGS
@given(data=st.binary(max_size=2000))
def test_random_bytes_as_a_demo_file(tmp_path, data):
    path = tmp_path / "random.npz"
    path.write_bytes(data)
    loads_or_names_the_file(load_demos, path)


@SETTINGS
@given(cut=st.floats(0.0, 1.0), flip=st.integers(0, 10_000))
def test_truncated_or_corrupted_demo_files(tmp_path, cut, flip):
    data = bytearray(valid_demo_bytes(tmp_path))
    data = data[: int(len(data) * cut)]
    if data:
        data[flip % len(data)] ^= 0xFF
    path = tmp_path / "broken.npz"
    path.write_bytes(bytes(data))
    loads_or_names_the_file(load_demos, path)


ARRAYS = st.one_of(
    st.integers(-3, 3).map(np.array), st.floats(allow_nan=True).map(np.array),
    st.text(max_size=5).map(np.array), st.complex_numbers(allow_nan=False).map(lambda z: np.array([z, z])),
    st.lists(st.floats(-1, 1), min_size=0, max_size=6).map(lambda v: np.array(v).reshape(-1, 1)),
    st.just(np.zeros((3, 2))), st.just(np.zeros((2, 1))),
)


@SETTINGS
@given(entries=st.dictionaries(st.sampled_from(["format", "num_demos", "demo0/observations", "demo0/actions",
                                                 "demo0/frames", "demo0/info/success"]), ARRAYS, max_size=6),
       right_format=st.booleans())
def test_archives_with_random_fields(tmp_path, entries, right_format):
    if right_format:
        entries["format"] = np.array("koi-sb3-demos/1")
    buffer = io.BytesIO()
    np.savez(buffer, **entries)
    path = tmp_path / "fields.npz"
    path.write_bytes(buffer.getvalue())
    loads_or_names_the_file(load_demos, path)


def test_a_npy_and_an_empty_file(tmp_path):
    npy = tmp_path / "array.npz"
    np.save(tmp_path / "array.npy", np.zeros(3))
    (tmp_path / "array.npy").rename(npy)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    zipped = tmp_path / "zip.npz"
    with zipfile.ZipFile(zipped, "w") as archive:
        archive.writestr("x.txt", "not an array")
    for path in (npy, empty, zipped):
        loads_or_names_the_file(load_demos, path)


JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                    max_leaves=20)
DEMO = Demonstration(np.cumsum(np.ones((11, 2)), axis=0), np.zeros((10, 1)))


@SETTINGS
@given(payload=JSON)
def test_random_json_as_a_key_state_file(tmp_path, payload):
    path = tmp_path / "keys.json"
    path.write_text(json.dumps(payload))
    loads_or_names_the_file(load_key_states, path, [DEMO])


@SETTINGS
@given(entry=st.fixed_dictionaries({}, optional={"semantic": JSON, "motion": JSON, "weights": JSON,
                                                  "motion_magnitudes": JSON}))
def test_key_state_entries_with_random_fields(tmp_path, entry):
    path = tmp_path / "keys.json"
    path.write_text(json.dumps({"format": "koi-sb3-keystates/1", "index_base": 0, "demos": [entry]}))
    loads_or_names_the_file(load_key_states, path, [DEMO])


@SETTINGS
@given(data=st.binary(max_size=300))
def test_random_bytes_as_a_key_state_file(tmp_path, data):
    path = tmp_path / "keys.json"
    path.write_bytes(data)
    loads_or_names_the_file(load_key_states, path, [DEMO])


def test_valid_files_still_load(tmp_path):
    path = tmp_path / "keys.json"
    save_key_states(path, [KeyStates(semantic=(5, 10), motion=(), weights=koi_weights(11, (5, 10)))])
    assert load_key_states(path, [DEMO])[0].semantic == (5, 10)
    demos = tmp_path / "d.npz"
    demos.write_bytes(valid_demo_bytes(tmp_path))
    assert load_demos(demos)[0].num_steps == 3

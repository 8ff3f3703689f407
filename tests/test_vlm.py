"""The VLM source against a real Chat Completions server on 127.0.0.1 that answers from a script."""

import json
import time

import numpy as np
import pytest
from typer.testing import CliRunner
from vlm_server import ScriptedServer

pytest.importorskip("openai")

from koi_sb3.demos import Demonstration
from koi_sb3.keystates.vlm import VLMError, VLMSemantic, VLMSettings, parse_json_answer

SUBGOALS = ["the gripper reaches the handle", "the drawer is open"]


@pytest.fixture
def demo():
    frames = np.zeros((41, 16, 16, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(41, dtype=np.uint8)[:, None, None] * 5
    return Demonstration(np.zeros((41, 3)), np.zeros((40, 1)), frames=frames)


def source(server, tmp_path, subgoals=(), **settings):
    options = {"timeout": 5.0, "max_retries": 2, "cache_dir": str(tmp_path / "cache"), **settings}
    return VLMSemantic(VLMSettings(model="test-model", base_url=server.url, **options), "open the drawer",
                       subgoals=subgoals, api_key="sk-secret-test-key")


def reply(payload):
    return ("json", json.dumps(payload))


def test_two_stages_with_a_good_answer(demo, tmp_path):
    server = ScriptedServer([reply({"subgoals": SUBGOALS}), reply({"frames": [1, 3]})])
    try:
        vlm = source(server, tmp_path)
        assert vlm(demo) == (10, 30)  # samples 0, 10, 20, 30, 40: frames 1 and 3
    finally:
        server.close()
    decompose, select = server.requests
    assert decompose["model"] == select["model"] == "test-model"
    assert "open the drawer" in decompose["messages"][0]["content"]
    parts = select["messages"][0]["content"]
    images = [p for p in parts if p["type"] == "image_url"]
    assert len(images) == 5 and images[0]["image_url"]["url"].startswith("data:image/png;base64,")
    assert images[0]["image_url"]["detail"] == "low"
    assert all(SUBGOALS[0] in p["text"] for p in parts[:1])
    assert server.headers[0]["authorization"] == "Bearer sk-secret-test-key"
    record = json.dumps(vlm.describe())
    assert "sk-secret" not in record and vlm.describe()["subgoals"] == SUBGOALS
    assert [t["stage"] for t in vlm.describe()["transcript"]] == ["decompose", "select"]
    for path in (tmp_path / "cache").iterdir():
        assert "sk-secret" not in path.read_text()


def test_given_subgoals_skip_stage_one_and_prose_is_tolerated(demo, tmp_path):
    server = ScriptedServer([("json", 'Looking at the frames... ```json\n{"frames": [2, 4]}\n``` Done.')])
    try:
        assert source(server, tmp_path, subgoals=SUBGOALS)(demo) == (20, 40)
    finally:
        server.close()
    assert len(server.requests) == 1


def test_out_of_order_answer_is_asked_again_with_the_error(demo, tmp_path):
    server = ScriptedServer([reply({"frames": [3, 1]}), reply({"frames": [1, 3]})])
    try:
        assert source(server, tmp_path, subgoals=SUBGOALS)(demo) == (10, 30)
    finally:
        server.close()
    retry = server.requests[1]["messages"]
    assert retry[1] == {"role": "assistant", "content": json.dumps({"frames": [3, 1]})}
    assert "strictly increasing" in retry[2]["content"]


def test_wrong_count_fails_with_the_answer_shown(demo, tmp_path):
    server = ScriptedServer([reply({"frames": [1]})] * 3)
    try:
        with pytest.raises(VLMError, match=r"no usable select answer in 3 attempts.*frames.*\[1\]"):
            source(server, tmp_path, subgoals=SUBGOALS)(demo)
    finally:
        server.close()
    assert len(server.requests) == 3


def test_out_of_range_frame_is_rejected(demo, tmp_path):
    server = ScriptedServer([reply({"frames": [1, 9]}), reply({"frames": [1, 4]})])
    try:
        assert source(server, tmp_path, subgoals=SUBGOALS)(demo) == (10, 40)
    finally:
        server.close()
    assert "0-based" in server.requests[1]["messages"][2]["content"]


def test_rate_limit_then_success_is_retried(demo, tmp_path):
    server = ScriptedServer([("status", 429), reply({"frames": [1, 3]})])
    try:
        assert source(server, tmp_path, subgoals=SUBGOALS)(demo) == (10, 30)
    finally:
        server.close()
    assert len(server.requests) == 2


def test_server_error_after_retries(demo, tmp_path):
    server = ScriptedServer([("status", 500)] * 3)
    try:
        with pytest.raises(VLMError, match="HTTP 500 after 2 retries"):
            source(server, tmp_path, subgoals=SUBGOALS)(demo)
    finally:
        server.close()
    assert len(server.requests) == 3


def test_hang_past_the_timeout(demo, tmp_path):
    server = ScriptedServer([("hang", 3.0)])
    try:
        start = time.monotonic()
        with pytest.raises(VLMError, match=r"did not answer within 0\.5 s"):
            source(server, tmp_path, subgoals=SUBGOALS, timeout=0.5, max_retries=0)(demo)
        assert time.monotonic() - start < 2.5
    finally:
        server.close()


def test_unreachable_server_and_missing_key(demo, tmp_path, monkeypatch):
    server = ScriptedServer([])
    url = server.url
    server.close()
    settings = VLMSettings(model="m", base_url=url, timeout=1.0, max_retries=0, cache_dir=str(tmp_path))
    with pytest.raises(VLMError, match=r"cannot reach http://127\.0\.0\.1"):
        VLMSemantic(settings, "task", subgoals=SUBGOALS)(demo)
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    hosted = VLMSettings(model="m", cache_dir=str(tmp_path / "empty"))
    with pytest.raises(VLMError, match="no API key: set OPENAI_API_KEY"):
        VLMSemantic(hosted, "task", subgoals=SUBGOALS)(demo)


def test_second_run_is_answered_from_the_cache(demo, tmp_path):
    server = ScriptedServer([reply({"subgoals": SUBGOALS}), reply({"frames": [1, 3]})])
    try:
        first = source(server, tmp_path)(demo)
        second_source = source(server, tmp_path)
        assert second_source(demo) == first
        assert len(server.requests) == 2 and second_source.client.requests_sent == 0
    finally:
        server.close()


def test_parse_errors():
    with pytest.raises(ValueError, match="no JSON"):
        parse_json_answer("I think frame three.", "frames")
    assert parse_json_answer('[1, 2]', "frames") == [1, 2]


def test_cli_vlm_without_model_fails_fast(tmp_path):
    from koi_sb3_cli.main import app

    from koi_sb3.demos import save_demos

    frames = np.zeros((11, 8, 8, 3), np.uint8)
    save_demos(tmp_path / "d.npz", [Demonstration(np.zeros((11, 2)), np.zeros((10, 1)), frames=frames)])
    result = CliRunner().invoke(app, ["keystates", str(tmp_path / "d.npz"), "--semantic", "vlm"])
    assert result.exit_code == 2 and "needs a model: set `--model`" in result.output
    result = CliRunner().invoke(app, ["train", "--semantic", "vlm", "--dry-run"])
    assert result.exit_code == 2 and "needs a model" in result.output


def test_cli_keystates_with_a_vlm_on_loopback(tmp_path, monkeypatch):
    from koi_sb3_cli.main import app

    from koi_sb3.demos import save_demos

    monkeypatch.setenv("HOME", str(tmp_path))  # the request cache goes to ~/.cache/koi-sb3/vlm
    monkeypatch.setenv("OPENAI_API_KEY", "sk-secret-test-key")
    frames = np.zeros((41, 16, 16, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(41, dtype=np.uint8)[:, None, None] * 5
    save_demos(tmp_path / "d.npz", [Demonstration(np.zeros((41, 3)), np.zeros((40, 1)), frames=frames)])
    server = ScriptedServer([reply({"subgoals": SUBGOALS}), reply({"frames": [1, 3]})])
    try:
        result = CliRunner().invoke(app, ["keystates", str(tmp_path / "d.npz"), "--env", "Pendulum-v1",
                                          "--semantic", "vlm", "--model", "test-model", "--base-url", server.url])
    finally:
        server.close()
    assert result.exit_code == 0, result.output
    assert [request["model"] for request in server.requests] == ["test-model", "test-model"]
    saved = json.loads((tmp_path / "d.keystates.json").read_text())["demos"][0]
    assert saved["semantic"] == [10, 30] and saved["semantic_source"]["model"] == "test-model"

"""Semantic key states from a vision-language model: the paper's Semantic Decomposition Module.

Stage 1 asks the model for the task's ordered subgoals (the last is the goal);
stage 2 sends every T-th demo frame with all subgoals in one query and asks for
one frame per subgoal, in time order (one subgoal per query confuses the order,
the paper reports). Any OpenAI-compatible Chat Completions endpoint with image
inputs works: the hosted API, or a local vLLM / Ollama / LM Studio server.

Every request is cached on disk by a hash of model, messages and images, so a
run can be replayed offline; the API key is never logged, printed or saved.

Example (against a server you run; see docs/vlm.md):
    >>> settings = VLMSettings(model="gpt-4o", base_url="http://127.0.0.1:8000/v1")
    >>> settings.describe()["model"]
    'gpt-4o'
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from koi_sb3._files import atomic_write_text
from koi_sb3.demos import Demonstration
from koi_sb3.keystates.semantic import validate_key_states

__all__ = [
    "PROMPTS",
    "CachedChatClient",
    "ChatClient",
    "OpenAIChatClient",
    "VLMError",
    "VLMSemantic",
    "VLMSettings",
    "parse_json_answer",
]

PROMPTS: dict[str, str] = {
    "decompose": (
        "You are helping a robot learn the manipulation task \"{task}\" from one demonstration.\n"
        "Decompose the task into a short, ordered list of subgoals: each one a state of the scene "
        "that is reached and can be seen in a camera image (for example \"the gripper holds the handle\"). "
        "Use between 2 and 4 subgoals; the last subgoal must be the task completed.\n"
        "Answer with JSON only: {{\"subgoals\": [\"...\", \"...\"]}}"
    ),
    "select": (
        "These are {count} frames of a robot demonstration of the task \"{task}\", in time order, "
        "labelled Frame 0 to Frame {last}.\n"
        "Subgoals, in order:\n{subgoals}\n"
        "For every subgoal, give the first frame in which it is achieved. The frames must be in "
        "increasing order (each subgoal is achieved after the previous one), one frame per subgoal.\n"
        "Answer with JSON only: {{\"frames\": [{example}]}}"
    ),
    "retry": "Your answer was not usable: {error}. Answer again with JSON only, in the format asked for.",
}


class VLMError(RuntimeError):
    """The model could not be reached, or never gave a usable answer."""


@dataclass(frozen=True)
class VLMSettings:
    """How to reach the model and what to send it (no API key here: it is never stored)."""

    model: str
    """Model name, e.g. gpt-4o, or the name a local server serves."""
    base_url: str | None = None
    """Chat Completions endpoint base (e.g. http://127.0.0.1:8000/v1); the hosted API when None."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key."""
    timeout: float = 60.0
    """Seconds before a request is abandoned."""
    max_retries: int = 3
    """Retries with exponential backoff on 429, 5xx, timeouts and dropped connections."""
    sample_every: int = 10
    """T: send every T-th demo frame (the paper's 10)."""
    max_images: int = 30
    """Cap on images per query; the stride grows past it."""
    image_size: int = 224
    """Side, in pixels, of the images sent."""
    detail: str = "low"
    """OpenAI image detail: low | high | auto."""
    answer_attempts: int = 3
    """Queries per stage before an unusable answer becomes an error."""
    cache_dir: str | None = None
    """Folder of the request cache; ~/.cache/koi-sb3/vlm when None."""
    prompts: dict[str, str] = field(default_factory=lambda: dict(PROMPTS))
    """Prompt templates (decompose, select, retry); override any of them."""

    def describe(self) -> dict[str, Any]:
        data = asdict(self)
        data.pop("cache_dir")
        return data


class ChatClient(Protocol):
    """Sends one Chat Completions request; returns the answer text."""

    def complete(self, model: str, messages: list[dict[str, Any]]) -> str: ...


class OpenAIChatClient:
    """The official `openai` client (the `vlm` extra); it does the timeouts, retries and backoff."""

    def __init__(self, settings: VLMSettings, api_key: str | None = None) -> None:
        try:
            import openai
        except ImportError as error:
            raise VLMError("the VLM source needs the `openai` package: pip install 'koi-sb3[vlm]'") from error
        key = api_key or os.environ.get(settings.api_key_env)
        if not key:
            if settings.base_url is None:
                raise VLMError(f"no API key: set {settings.api_key_env} (or pass `api_key`) for the hosted API")
            key = "not-needed"  # local servers (vLLM, Ollama, LM Studio) accept any key
        self._openai = openai
        self._client = openai.OpenAI(api_key=key, base_url=settings.base_url, timeout=settings.timeout,
                                     max_retries=settings.max_retries)
        self.settings = settings

    def complete(self, model: str, messages: list[dict[str, Any]]) -> str:
        openai, where = self._openai, self.settings.base_url or "the hosted OpenAI API"
        try:
            response = self._client.chat.completions.create(model=model, messages=messages)  # type: ignore[arg-type]
        except openai.APITimeoutError as error:
            raise VLMError(f"{where} did not answer within {self.settings.timeout:g} s "
                           f"({self.settings.max_retries} retries)") from error
        except openai.APIConnectionError as error:
            raise VLMError(f"cannot reach {where}: is the server running?") from error
        except openai.AuthenticationError as error:
            raise VLMError(f"{where} refused the API key (HTTP 401)") from error
        except openai.APIStatusError as error:
            raise VLMError(f"{where} answered HTTP {error.status_code} after {self.settings.max_retries} retries: "
                           f"{_short(str(error.message))}") from error
        content = response.choices[0].message.content if response.choices else None
        if not content:
            raise VLMError(f"{where} returned an empty answer")
        return content


def _short(text: str, limit: int = 300) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


class CachedChatClient:
    """Answers from a disk cache keyed by ``sha256(model, messages)``; asks ``client`` on a miss."""

    def __init__(self, client: ChatClient | None, cache_dir: str | os.PathLike[str]) -> None:
        self.client, self.cache_dir = client, Path(cache_dir)
        self.requests_sent = 0

    @staticmethod
    def key(model: str, messages: list[dict[str, Any]]) -> str:
        return hashlib.sha256(json.dumps([model, messages], sort_keys=True).encode()).hexdigest()

    def complete(self, model: str, messages: list[dict[str, Any]]) -> str:
        path = self.cache_dir / f"{self.key(model, messages)}.json"
        if path.is_file():
            return str(json.loads(path.read_text())["answer"])
        if self.client is None:
            raise VLMError(f"no cached answer for this request in {self.cache_dir} and no model client to ask")
        answer = self.client.complete(model, messages)
        self.requests_sent += 1
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps({"model": model, "answer": answer}) + "\n")
        return answer


def parse_json_answer(text: str, field_name: str) -> Any:
    """The value of ``field_name`` in the first JSON object of ``text`` (prose and code fences allowed).

    Example:
        >>> parse_json_answer('Sure! ```json\\n{"frames": [2, 5]}\\n``` Hope it helps.', "frames")
        [2, 5]
    """
    decoder = json.JSONDecoder()
    for match in re.finditer(r"[{\[]", text):
        try:
            value, _ = decoder.raw_decode(text[match.start():])
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict) and field_name in value:
            return value[field_name]
        if isinstance(value, list):
            return value
    raise ValueError(f"no JSON with a {field_name!r} field in the answer")


def _image_part(frame: np.ndarray, size: int, detail: str) -> dict[str, Any]:
    resized = cv2.resize(np.ascontiguousarray(frame), (size, size), interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", cv2.cvtColor(resized, cv2.COLOR_RGB2BGR))
    if not ok:
        raise VLMError("could not encode a frame as PNG")
    url = "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()
    return {"type": "image_url", "image_url": {"url": url, "detail": detail}}


class VLMSemantic:
    """A :class:`koi_sb3.keystates.SemanticSource` backed by a vision-language model.

    Args:
        settings: model, endpoint and query settings.
        client: a :class:`ChatClient` (wrapped in the disk cache); an
            :class:`OpenAIChatClient` from ``settings`` when None.
        task: the task description (the paper uses the task's name).
        subgoals: skip stage 1 and use these (the public code's hand-written subgoals).
        api_key: overrides the key from ``settings.api_key_env``; used, never stored.
    """

    def __init__(self, settings: VLMSettings, task: str, *, subgoals: Sequence[str] = (),
                 client: ChatClient | None = None, api_key: str | None = None) -> None:
        self.settings, self.task, self.given_subgoals = settings, task, tuple(subgoals)
        cache = settings.cache_dir or Path.home() / ".cache" / "koi-sb3" / "vlm"
        self.client = CachedChatClient(client if client is not None else _LazyClient(settings, api_key), cache)
        self.transcript: list[dict[str, Any]] = []
        self.subgoals: tuple[str, ...] = tuple(subgoals)

    def describe(self) -> dict[str, Any]:
        return {"source": "vlm", "task": self.task, "subgoals": list(self.subgoals),
                "subgoals_given": bool(self.given_subgoals), **self.settings.describe(),
                "transcript": self.transcript}

    def _ask(self, stage: str, messages: list[dict[str, Any]], field_name: str, check: Any) -> Any:
        messages = list(messages)
        answer = ""
        for _ in range(max(1, self.settings.answer_attempts)):
            answer = self.client.complete(self.settings.model, messages)
            self.transcript.append({"stage": stage, "answer": answer})
            try:
                return check(parse_json_answer(answer, field_name))
            except (ValueError, TypeError) as error:
                messages += [{"role": "assistant", "content": answer},
                             {"role": "user", "content": self.settings.prompts["retry"].format(error=error)}]
        raise VLMError(f"the model gave no usable {stage} answer in {self.settings.answer_attempts} attempts; "
                       f"its last answer was: {_short(answer)!r}")

    def decompose(self) -> tuple[str, ...]:
        """Stage 1: ordered subgoals of the task (the last one is the goal)."""
        prompt = self.settings.prompts["decompose"].format(task=self.task)

        def check(value: Any) -> tuple[str, ...]:
            if not isinstance(value, list) or not value or not all(isinstance(v, str) and v.strip() for v in value):
                raise ValueError("`subgoals` must be a non-empty list of strings")
            return tuple(v.strip() for v in value)

        return self._ask("decompose", [{"role": "user", "content": prompt}], "subgoals", check)

    def sampled_states(self, demo: Demonstration) -> list[int]:
        """The demo states whose frames are sent: every T-th and the last, the stride growing past ``max_images``."""
        stride = max(self.settings.sample_every, -(-demo.num_states // max(self.settings.max_images - 1, 1)))
        states = list(range(0, demo.num_states, stride))
        return states if states[-1] == demo.num_states - 1 else [*states, demo.num_states - 1]

    def __call__(self, demo: Demonstration) -> tuple[int, ...]:
        if demo.frames is None:
            raise ValueError("the VLM source needs rendered frames in the demo (`koi-sb3 collect` records them)")
        self.transcript = []
        self.subgoals = self.given_subgoals or self.decompose()
        states = self.sampled_states(demo)
        listing = "\n".join(f"{i + 1}. {goal}" for i, goal in enumerate(self.subgoals))
        example = ", ".join(["<frame>"] * len(self.subgoals))
        prompt = self.settings.prompts["select"].format(task=self.task, count=len(states), last=len(states) - 1,
                                                        subgoals=listing, example=example)
        content: list[dict[str, Any]] = [{"type": "text", "text": prompt}]
        for k, state in enumerate(states):
            content += [{"type": "text", "text": f"Frame {k}:"},
                        _image_part(demo.frames[state], self.settings.image_size, self.settings.detail)]

        def check(value: Any) -> tuple[int, ...]:
            if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
                raise ValueError("`frames` must be a list of integers")
            if len(value) != len(self.subgoals):
                raise ValueError(f"expected {len(self.subgoals)} frames (one per subgoal), got {len(value)}")
            validate_key_states(value, len(states), "frames")
            return tuple(value)

        frames = self._ask("select", [{"role": "user", "content": content}], "frames", check)
        return tuple(states[k] for k in frames)


class _LazyClient:
    """Builds the OpenAI client on the first cache miss, so a fully cached run needs no key or server."""

    def __init__(self, settings: VLMSettings, api_key: str | None) -> None:
        self.settings, self.api_key = settings, api_key
        self.client: OpenAIChatClient | None = None

    def complete(self, model: str, messages: list[dict[str, Any]]) -> str:
        if self.client is None:
            self.client = OpenAIChatClient(self.settings, self.api_key)
        return self.client.complete(model, messages)

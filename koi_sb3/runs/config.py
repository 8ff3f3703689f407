"""Run configuration: frozen dataclasses, one docstring per field; the CLI only fills them in.

Example:
    >>> config = TrainConfig(task="drawer-open-v3", method="rot", steps=5000)
    >>> config.key_state_recipe()
    (None, 'none')
    >>> TrainConfig(task="drawer-open-v3").key_state_recipe()
    ('auto', 'flow')
"""

from __future__ import annotations

import difflib
import json
import types
import typing
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from koi_sb3.choices import (
    DEMO_LENGTHS,
    FEATURES,
    MARGINAL_PRESETS,
    MOTION_SOURCES,
    OBSERVATION_MODES,
    PIXEL_REWARD_FEATURES,
    POLICY_INPUTS,
    SEMANTIC_SOURCES,
    DemoLength,
    Features,
    MarginalPreset,
    MotionSource,
    ObservationMode,
    PixelRewardFeatures,
    PolicyInputs,
    SemanticSourceName,
    check_choice,
)
from koi_sb3.learner.presets import LEARNER_SETTINGS, learner_settings
from koi_sb3.ot.families import check_reward

__all__ = ["CONFIG_FORMAT", "METHODS", "PROTOCOLS", "SEMANTIC_SOURCES", "TrainConfig", "checked_field_value",
           "config_for_protocol", "config_from_json", "migrate_config", "split_learner_settings", "with_settings"]

CONFIG_FORMAT = 2
"""The version of config.json's layout (``format``); :func:`config_from_json` migrates format 1."""

# Method -> (semantic source, motion source). "task" means the configured semantic source.
METHODS: dict[str, tuple[str | None, MotionSource]] = {
    "koi": ("task", "flow"),
    "rot": (None, "none"),
    "bc": (None, "none"),
    "koi-no-mcm": ("task", "none"),
    "koi-no-sdm": ("uniform", "flow"),
    "koi-no-both": ("uniform", "none"),
}

# Env protocols: where episodes start, how long they run, how the run is evaluated, what the demos and
# the OT reward compare. The learner is not part of a protocol (it is `learner`, the same on every env).
# "paper": the public KOI code's Meta-World setting (a random task variation at every reset, action repeat
# 2, 50 evaluation episodes every 10,000 frames, BC trained for the paper's 50,000 steps).
# "fixed-variation": train and evaluate on the demo's own variation with no action repeat, the demo cut
# after its success, the learner seeing the 39 values. "native": any other suite's env as it comes (its
# own episode limit, no action repeat), z-scored OT features, 10 evaluation episodes. "libero": the paper's
# LIBERO setting (a random one of the task's 50 initial states at every reset, 200-step cap, 128x128
# images, 5 demos, +5 reward per step of a successful episode).
PROTOCOLS: dict[str, dict[str, Any]] = {
    "paper": {"task_variation": None, "action_repeat": 2, "max_episode_steps": 150, "bc_steps": 50_000,
              "eval_every": 5000, "eval_episodes": 50},
    "fixed-variation": {"task_variation": 0, "action_repeat": 1, "max_episode_steps": 150, "bc_steps": 2000,
                        "eval_every": 2000, "eval_episodes": 1, "policy_inputs": "observation", "demo_length": "cut"},
    "native": {"task_variation": None, "action_repeat": 1, "max_episode_steps": None, "bc_steps": 10_000,
               "eval_every": 5000, "eval_episodes": 10, "features": "standardized"},
    "libero": {"task_variation": None, "action_repeat": 1, "max_episode_steps": 200, "bc_steps": 50_000,
               "eval_every": 10_000, "eval_episodes": 50, "features": "standardized", "num_demos": 5,
               "success_bonus": 5.0, "frame_stack": 1, "image_size": 128},
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything `koi-sb3 train` needs; saved as config.json in the run directory.

    The env and its protocol, the demos, the key states and the OT reward are fields; the learner is
    ``learner`` (a preset of :mod:`koi_sb3.learner.presets`) with ``learner_kwargs`` on top, resolved by the
    same function :class:`koi_sb3.KOIDDPG` uses (:meth:`resolved_learner`).
    """

    suite: str = "metaworld"
    """Where the env comes from: metaworld | gymnasium (any registered id or module:Attr entry point) | a suite
    registered under the koi_sb3.suites entry point group (koi_sb3.suites)."""
    task: str = "drawer-open-v3"
    """The suite's task: a Meta-World v3 task name, or for suite=gymnasium an env id (Pendulum-v1) or an entry
    point (my_pkg.envs:ReachEnv)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the env's constructor (suite=gymnasium; JSON values)."""
    success_key: str = "is_success"
    """The info key that says an episode succeeded (read at its last step; suite=gymnasium)."""
    obs: ObservationMode = "state"
    """Observation mode: state (the env's own observation vector) | pixels (the last frame_stack rendered frames,
    channel-first uint8) | pixels+state (a Dict of both; the suite says which it has)."""
    policy_inputs: PolicyInputs = "auto"
    """What the actor and critic see of a state observation: observation (the env's vector as it is) | relative
    (Meta-World: hand minus object, object minus goal, the gripper and the object's orientation, 11 values that do
    not move with the task variation: koi_sb3.suites.metaworld.features.relative_state) | auto (relative for
    Meta-World state runs, observation elsewhere). The OT reward and the key states still come from the full
    observation."""
    frame_stack: int = 3
    """Frames per pixel observation (the paper's 3)."""
    image_size: int = 84
    """Side of the rendered frames in pixels (the paper's 84); demos for pixel runs are recorded at it."""
    pixel_reward_features: PixelRewardFeatures = "target-encoder"
    """What the OT cost compares with pixel observations: target-encoder (a copy of the encoder and the actor's
    trunk, refreshed every reward_refresh_steps: the public code) | random-encoder (fixed random weights) | raw."""
    reward_refresh_steps: int = 10_000
    """Env steps between refreshes of the target-encoder reward features (the public code's 10,000)."""
    method: str = "koi"
    """koi | rot (uniform marginal) | bc (no fine-tuning) | koi-no-mcm | koi-no-sdm | koi-no-both."""
    reward: str = "ot"
    """The sequence-matching reward: ot (KOI's and ROT's entropic OT) | temporal-ot | dtw | orca | pwil
    (koi_sb3.ot.families); the method's marginal goes to ot, temporal-ot and pwil, dtw and orca match every
    demo state alike."""
    reward_kwargs: dict[str, Any] = field(default_factory=dict)
    """The reward family's parameters over their defaults (`--set 'reward_kwargs={"mask_k": 5}'`)."""
    learner: str = "koi"
    """The learner preset: koi (the measured default: BC proposals with a calibrated margin, RLPD's critic pieces)
    | paper (the public KOI/ROT code's learner); see koi_sb3.learner.presets."""
    learner_kwargs: dict[str, Any] = field(default_factory=dict)
    """Learner settings over the preset (`--set bc_alpha=0.05` goes here): any of
    koi_sb3.learner.presets.LEARNER_SETTINGS."""
    steps: int = 20_000
    """Online env steps of fine-tuning."""
    seed: int = 0
    """Seed of the networks, exploration noise and replay sampling."""
    task_seed: int = 0
    """Seed of the Meta-World task variations (object and goal positions)."""
    protocol: str = "paper"
    """The preset the run's protocol fields came from: paper | fixed-variation (Meta-World) | native | libero
    (see PROTOCOLS)."""
    task_variation: int | None = None
    """Variation to train and evaluate on (the demo's is 0); None samples one at every reset (the paper)."""
    action_repeat: int = 2
    """Simulator steps per agent action (the public code's 2); demos are recorded with it."""
    max_episode_steps: int | None = 150
    """Agent steps per episode (the public KOI code's 150); None keeps the env's own limit (suite=gymnasium)."""
    demos: str | None = None
    """Demo file (.npz); collected from the scripted expert into the run directory when None."""
    num_demos: int = 1
    """Demonstrations to collect when `demos` is None (the paper: 1); a run's config.json records how many it used
    (all of a given `demos` file's)."""
    demo_length: DemoLength = "auto"
    """Recorded expert demos: cut (Meta-World: 10 steps after the first success) | full (Meta-World: the whole
    training episode, max_episode_steps, where the expert is still successful at its end, as the public code's; where
    it has drifted off its success by then, as door-open's expert does, the expert held still from 5 steps after its
    first success to the end) | auto (the suite's choice: full for Meta-World, the suite's own recording elsewhere)."""
    semantic: SemanticSourceName = "auto"
    """Semantic key-state source for koi / koi-no-mcm: auto | info | manual | uniform | uvd | vlm. auto: info where
    every demo records the suite's subgoal flags and each turns true (Meta-World, LIBERO, an env that reports
    success), else uvd on the observations, which needs no flags (keystates.json and the CLI say which ran)."""
    semantic_indices: tuple[int, ...] = ()
    """0-based key states for semantic=manual (the last one is the goal)."""
    semantic_flags: tuple[str, ...] = ()
    """Info flags for semantic=info; when empty, the suite's for the task (Meta-World's presets; elsewhere
    is_success, which the gymnasium suite sets from success_key)."""
    semantic_every: int = 10
    """Spacing of uniform key states (the ablations' 10)."""
    vlm_model: str | None = None
    """Model name for semantic=vlm (an OpenAI-compatible Chat Completions endpoint with images)."""
    vlm_base_url: str | None = None
    """Endpoint base URL for semantic=vlm; the hosted OpenAI API when None. The key comes from OPENAI_API_KEY."""
    vlm_subgoals: tuple[str, ...] = ()
    """Subgoals for semantic=vlm (skips the decomposition stage); asked from the model when empty."""
    vlm_cache_dir: str | None = None
    """Cache of VLM requests and answers; ~/.cache/koi-sb3/vlm when None."""
    motion: MotionSource | None = None
    """Override of the method's motion source: flow | uniform | state | none."""
    marginal: MarginalPreset = "public-code"
    """Marginal preset: public-code (variances, uniform floor) | paper (std devs, no floor)."""
    features: Features = "relative"
    """OT features: relative (Meta-World positions relative to the object and goal, z-scored on the demos: see
    koi_sb3.suites.metaworld.features.RelativeMetaWorldFeatures) | standardized (the observations z-scored) | raw
    observations."""
    feature_min_std: float = 0.05
    """Floor of the standardiser's per-dimension std (observation units)."""
    reward_target: float = 10.0
    """The first episode's rewards are scaled to sum to -reward_target (the public code's rule)."""
    success_bonus: float = 0.0
    """Added to every step's reward of an episode that ends in success (the paper's LIBERO setting: 5)."""
    bc_steps: int = 50_000
    """Behaviour-cloning gradient steps before fine-tuning (the paper's 50,000)."""
    eval_every: int = 5000
    """Env steps between evaluations (the public code: 10,000 frames)."""
    eval_episodes: int = 50
    """Episodes per evaluation (deterministic policy, success at the final step; the public code's 50)."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints."""
    keep_replay_buffer: bool = False
    """Keep checkpoints/latest_replay_buffer.pkl once the run has finished (it is deleted otherwise)."""
    keep_checkpoints: bool = False
    """Also keep every checkpoint's model as checkpoints/step_N.zip (no replay buffer; about 4 MB each with the
    256x256 networks), so the run can be probed afterwards where it dipped."""

    def __post_init__(self) -> None:
        check_choice("method", self.method, tuple(METHODS))
        check_choice("semantic source", self.semantic, SEMANTIC_SOURCES)
        if self.motion is not None:
            check_choice("motion source", self.motion, MOTION_SOURCES)
        check_choice("features", self.features, FEATURES)
        check_choice("protocol", self.protocol, tuple(PROTOCOLS))
        check_choice("obs", self.obs, OBSERVATION_MODES)
        check_choice("policy_inputs", self.policy_inputs, POLICY_INPUTS)
        check_choice("demo_length", self.demo_length, DEMO_LENGTHS)
        check_choice("pixel_reward_features", self.pixel_reward_features, PIXEL_REWARD_FEATURES)
        check_choice("marginal preset", self.marginal, MARGINAL_PRESETS)
        if not isinstance(self.reward_kwargs, dict):
            raise ValueError(f"`reward_kwargs` must be a JSON object of reward parameters, got {self.reward_kwargs!r}")
        check_reward(self.reward, self.reward_kwargs)
        if not isinstance(self.learner_kwargs, dict):
            raise ValueError(f"`learner_kwargs` must be a JSON object of learner settings, got {self.learner_kwargs!r}")
        self.resolved_learner()  # every learner rule is checked where KOIDDPG checks it
        if self.policy_inputs == "relative" and self.obs != "state":
            raise ValueError(f"policy_inputs={self.policy_inputs} maps state observations; obs={self.obs} has "
                             "pixels: use policy_inputs=observation")
        if self.task_variation is not None and not 0 <= self.task_variation < 50:
            raise ValueError(f"`task_variation` must be in [0, 49] or null, got {self.task_variation}")
        if not isinstance(self.env_kwargs, dict):
            raise ValueError(f"`env_kwargs` must be a JSON object of keyword arguments, got {self.env_kwargs!r}")
        try:
            json.dumps(self.env_kwargs)
        except TypeError as error:
            raise ValueError(f"`env_kwargs` must hold JSON values (it is saved in config.json): {error}") from None
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"`max_episode_steps` must be >= 1 or null, got {self.max_episode_steps}")
        if self.semantic == "vlm" and not self.vlm_model and self.method in ("koi", "koi-no-mcm"):
            raise ValueError("semantic=vlm needs a model: set `vlm_model` and, for a local server, `vlm_base_url`; "
                             "the API key comes from OPENAI_API_KEY")
        if self.semantic == "manual" and not self.semantic_indices and self.method in ("koi", "koi-no-mcm"):
            raise ValueError("semantic=manual needs `semantic_indices` (0-based, one per subgoal)")
        for name in ("steps", "bc_steps", "eval_every", "eval_episodes", "checkpoint_every", "num_demos",
                     "action_repeat", "frame_stack", "image_size", "reward_refresh_steps"):
            minimum = 0 if name in ("steps", "bc_steps") else 1
            if getattr(self, name) < minimum:
                raise ValueError(f"`{name}` must be >= {minimum}, got {getattr(self, name)}")

    def resolved_learner(self) -> dict[str, Any]:
        """Every learner setting of the run: ``learner`` for this ``obs`` with ``learner_kwargs`` on top.

        Example:
            >>> config = TrainConfig(learner_kwargs={"bc_alpha": 0.1})
            >>> config.resolved_learner()["bc_alpha"], TrainConfig(obs="pixels").resolved_learner()["proposals"]
            (0.1, 'calibrated-mixed')
        """
        return learner_settings(self.learner, pixels=self.obs != "state", **self.learner_kwargs)

    def key_state_recipe(self) -> tuple[str | None, MotionSource]:
        """(semantic source or None for the uniform marginal, motion source) for this method."""
        semantic, motion = METHODS[self.method]
        if semantic == "task":
            semantic = self.semantic
        if semantic is None:
            return None, "none"
        return semantic, self.motion or motion

    def to_json(self) -> dict[str, Any]:
        """The config as JSON values, with its ``format`` (:data:`CONFIG_FORMAT`) first."""
        data = {"format": CONFIG_FORMAT, **asdict(self)}
        data["learner_kwargs"] = {key: list(value) if isinstance(value, tuple) else value
                                  for key, value in self.learner_kwargs.items()}
        return {key: list(value) if isinstance(value, tuple) else value for key, value in data.items()}


def config_for_protocol(protocol: str, **values: Any) -> TrainConfig:
    """A config with a protocol preset's fields, then ``values`` on top; learner settings among ``values``
    (``bc_alpha=0.1``) go into ``learner_kwargs``.

    Example:
        >>> config_for_protocol("fixed-variation", steps=100).task_variation
        0
        >>> config_for_protocol("paper", bc_alpha=0.1).learner_kwargs
        {'bc_alpha': 0.1}
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    fields_, learner = split_learner_settings({**PROTOCOLS[protocol], **values})
    kwargs = {**fields_.pop("learner_kwargs", {}), **learner}
    return TrainConfig(protocol=protocol, **fields_, learner_kwargs=kwargs)


def with_settings(config: TrainConfig, **values: Any) -> TrainConfig:
    """``config`` with ``values`` set: fields by name, learner settings into ``learner_kwargs``.

    Example:
        >>> with_settings(TrainConfig(), steps=10, tau=0.02).learner_kwargs
        {'tau': 0.02}
    """
    fields_, learner = split_learner_settings(values)
    kwargs = {**config.learner_kwargs, **fields_.pop("learner_kwargs", {}), **learner}
    return replace(config, **fields_, learner_kwargs=kwargs)


def split_learner_settings(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``values`` as (TrainConfig fields, learner settings), by name.

    Example:
        >>> split_learner_settings({"steps": 10, "tau": 0.02})
        ({'steps': 10}, {'tau': 0.02})
    """
    learner = {key: value for key, value in values.items() if key in LEARNER_SETTINGS}
    return {key: value for key, value in values.items() if key not in learner}, learner


# Fields of format 1 (no `format` key) that were learner settings, and the ones removed since.
_FORMAT_1_REMOVED = {"critic_warmup_steps": 0, "conservative_weight": 0.0, "noiseless_episode_every": 0,
                     "return_gate": 0, "bc_on_replay": False, "margin_floor": "none", "reward_scale_episodes": 1}
_FORMAT_1_DROPPED = ("return_gate_z", "conservative_form", "bc_proposals", "proposal_margin", "margin_probes",
                     "proposal_margin_episodes", "margin_probe_every", "bc_batch_size", "bc_learning_rate",
                     "augmentation_pad", "torch_threads", "device")


def config_from_json(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a config from config.json; one written before ``format`` 2 goes through :func:`migrate_config`."""
    if data.get("format", 1) != CONFIG_FORMAT:
        data = migrate_config(data)
    known = {f.name for f in fields(TrainConfig)}
    values: dict[str, Any] = {key: tuple(value) if isinstance(value, list) else value for key, value in data.items()
                              if key in known}
    return TrainConfig(**values)


def migrate_config(data: dict[str, Any]) -> dict[str, Any]:
    """A format-1 config.json (learner settings as fields) as format 2, or a ValueError that says what to do.

    The learner becomes ``koi`` with the settings it resolved to that differ from koi's as
    ``learner_kwargs``; a run made with an option this version no longer has is refused.
    """
    if data.get("format", 1) != 1:
        raise ValueError(f"config.json has format {data.get('format')!r}; this koi-sb3 reads formats 1 and "
                         f"{CONFIG_FORMAT}: use the koi-sb3 version that wrote it")
    if "protocol" not in data:
        raise ValueError("config.json predates protocols: start the run afresh with this version")
    for name, off in _FORMAT_1_REMOVED.items():
        if data.get(name, off) != off:
            raise ValueError(f"the run was made with `{name}={data[name]}`, an option this koi-sb3 no longer has "
                             "(it was measured not to help: docs/concepts.md); start it afresh, or use the version "
                             "that made it")
    resolved = {"critic_layer_norm": data.get("resolved_critic_layer_norm", data.get("critic_layer_norm")),
                "demo_batch_fraction": data.get("resolved_demo_batch_fraction", data.get("demo_batch_fraction")),
                "proposals": _format_1_proposals(data)}
    learner = {**{key: data[key] for key in LEARNER_SETTINGS if key in data}, **resolved}
    koi = learner_settings("koi", pixels=data.get("obs", "state") != "state")
    kwargs = {key: value for key, value in learner.items()
              if value is not None and value != "auto" and _differs(value, koi[key])}
    migrated = {key: value for key, value in data.items()
                if key not in LEARNER_SETTINGS and key not in _FORMAT_1_REMOVED and key not in _FORMAT_1_DROPPED}
    return {**migrated, "format": CONFIG_FORMAT, "learner": "koi", "learner_kwargs": kwargs}


def _format_1_proposals(data: dict[str, Any]) -> str:
    if not data.get("bc_proposals", False):
        return "off"
    if data.get("proposal_margin", 0.0) != "calibrated":
        return "ibrl"
    return "calibrated" if data.get("resolved_margin_probes", data.get("margin_probes")) == "pure" \
        else "calibrated-mixed"


def _differs(value: Any, preset: Any) -> bool:
    return (list(value) if isinstance(value, tuple | list) else value) != \
        (list(preset) if isinstance(preset, tuple | list) else preset)


def checked_field_value(key: str, value: Any) -> Any:
    """``value`` (as parsed from JSON or TOML) for TrainConfig field ``key``, or a ValueError naming both.

    Lists become tuples and integers given for a float field become floats.

    Example:
        >>> checked_field_value("net_arch", [64, 64])
        (64, 64)
        >>> checked_field_value("steps", "many")
        Traceback (most recent call last):
        ...
        ValueError: `steps` takes an integer; got 'many'
    """
    if key in LEARNER_SETTINGS:
        setting: Any = tuple(value) if isinstance(value, list) else value
        return learner_settings("koi", **{key: setting})[key]
    hints = typing.get_type_hints(TrainConfig)
    if key not in hints:
        names = sorted({*hints, *LEARNER_SETTINGS} - {"learner_kwargs"})
        close = difflib.get_close_matches(key, names, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ValueError(f"unknown config field `{key}`{hint}; the fields and learner settings are: {', '.join(names)}")
    value = tuple(value) if isinstance(value, list) else value
    expected = hints[key]
    if not _matches(value, expected):
        raise ValueError(f"`{key}` takes {_describe(expected)}; got {value!r}")
    takes_float = expected is float or float in typing.get_args(expected)
    return float(value) if takes_float and isinstance(value, int) and not isinstance(value, bool) else value


def _matches(value: Any, expected: Any) -> bool:
    """Whether a parsed value fits a TrainConfig field's type (int, float, bool, str, optional, tuple)."""
    origin, arguments = typing.get_origin(expected), typing.get_args(expected)
    if origin in (types.UnionType, typing.Union):
        return any(_matches(value, argument) for argument in arguments)
    if expected is type(None):
        return value is None
    if origin is typing.Literal:
        return value in arguments
    if origin is dict:
        return isinstance(value, dict)
    if origin is tuple:
        return isinstance(value, tuple) and all(_matches(item, arguments[0]) for item in value)
    if expected is bool:
        return isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, expected)


def _describe(expected: Any) -> str:
    origin, arguments = typing.get_origin(expected), typing.get_args(expected)
    if origin in (types.UnionType, typing.Union):
        # A union of Literals (a named choice plus "auto") reads as one list of choices.
        choices = [c for a in arguments if typing.get_origin(a) is typing.Literal for c in typing.get_args(a)]
        others = [_describe(a) for a in arguments if typing.get_origin(a) is not typing.Literal]
        return " or ".join(([_one_of(choices)] if choices else []) + others)
    if expected is type(None):
        return "null"
    if origin is typing.Literal:
        return _one_of(arguments)
    if origin is dict:
        return 'a JSON object such as {"g": 9.81}'
    if origin is tuple:
        example = "[1024,1024]" if arguments[0] is int else '["near_object","success"]'
        return f"a JSON list of {'integers' if arguments[0] is int else 'strings'} such as {example}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(expected, str(expected))


def _one_of(choices: Sequence[Any]) -> str:
    return str(choices[0]) if len(choices) == 1 else "one of " + ", ".join(str(choice) for choice in choices)


def dumps(config: TrainConfig, **extra: Any) -> str:
    """The config as indented JSON, with extra top-level entries (versions, git revision)."""
    return json.dumps({**config.to_json(), **extra}, indent=2, sort_keys=False)

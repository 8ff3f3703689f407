"""Run configuration: frozen dataclasses, one docstring per field; the CLI only fills them in.

Example:
    >>> config = TrainConfig(task="drawer-open-v3", method="rot", steps=5000)
    >>> config.key_state_recipe()
    (None, 'none')
    >>> TrainConfig(task="drawer-open-v3").key_state_recipe()
    ('auto', 'flow')
"""

from __future__ import annotations

import json
import types
import typing
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

from koi_sb3.choices import (
    BC_LOSS_FORMS,
    BC_WEIGHT_MODES,
    CONSERVATIVE_FORMS,
    DEMO_LENGTHS,
    FEATURES,
    MARGIN_FLOORS,
    MARGIN_PROBES,
    MARGINAL_PRESETS,
    MOTION_SOURCES,
    NETWORKS,
    OBSERVATION_MODES,
    PIXEL_REWARD_FEATURES,
    POLICY_INPUTS,
    PRECISIONS,
    SEMANTIC_SOURCES,
    BCLossForm,
    BCWeightMode,
    ConservativeForm,
    DemoLength,
    Features,
    MarginalPreset,
    MarginFloor,
    MarginProbes,
    MotionSource,
    NetShape,
    ObservationMode,
    PixelRewardFeatures,
    PolicyInputs,
    Precision,
    SemanticSourceName,
    check_choice,
)

__all__ = ["METHODS", "PROTOCOLS", "SEMANTIC_SOURCES", "TrainConfig", "checked_field_value",
           "config_for_protocol", "config_from_json"]

# Method -> (semantic source, motion source). "task" means the configured semantic source.
METHODS: dict[str, tuple[str | None, MotionSource]] = {
    "koi": ("task", "flow"),
    "rot": (None, "none"),
    "bc": (None, "none"),
    "koi-no-mcm": ("task", "none"),
    "koi-no-sdm": ("uniform", "flow"),
    "koi-no-both": ("uniform", "none"),
}

# Evaluation protocols. "paper": the public KOI code's Meta-World setting (a random task
# variation at every reset, action repeat 2, 6,000 seed steps, 50 evaluation episodes every
# 10,000 frames, BC trained for the paper's 50,000 steps). "fixed-variation": train and
# evaluate on the demo's own variation with no action repeat (this project's first setting:
# one deterministic evaluation episode is all there is to see). "native": any other suite's env
# as it comes (its own episode limit, no action repeat), z-scored OT features, 10 evaluation episodes.
# Meta-World's "paper" protocol also takes the learner's defaults of session 11 (relative policy inputs,
# full-length demos, the calibrated proposal margin) and, through "auto", RLPD's critic pieces of session 13 for
# state observations; "fixed-variation" keeps the settings it was measured with.
# "libero": the paper's LIBERO setting (a random one of the task's 50 initial states at every reset, 200-step
# cap, no action repeat or frame stack, 128x128 images, 5 demos, exploration std 0.05, +5 reward per step of a
# successful episode).
PROTOCOLS: dict[str, dict[str, Any]] = {
    "paper": {"task_variation": None, "action_repeat": 2, "max_episode_steps": 150, "learning_starts": 6000,
              "bc_steps": 50_000, "eval_every": 5000, "eval_episodes": 50, "bc_weight_mode": "qfilter"},
    "fixed-variation": {"task_variation": 0, "action_repeat": 1, "max_episode_steps": 150, "learning_starts": 1000,
                        "bc_steps": 2000, "eval_every": 2000, "eval_episodes": 1, "bc_weight_mode": "linear",
                        "policy_inputs": "observation", "demo_length": "cut", "proposal_margin": 0.0,
                        "critic_layer_norm": False, "demo_batch_fraction": 0.0},
    "native": {"task_variation": None, "action_repeat": 1, "max_episode_steps": None, "learning_starts": 1000,
               "bc_steps": 10_000, "eval_every": 5000, "eval_episodes": 10, "bc_weight_mode": "qfilter",
               "features": "standardized", "proposal_margin": 0.0},
    "libero": {"task_variation": None, "action_repeat": 1, "max_episode_steps": 200, "learning_starts": 6000,
               "bc_steps": 50_000, "eval_every": 10_000, "eval_episodes": 50, "bc_weight_mode": "qfilter",
               "features": "standardized", "num_demos": 5, "exploration_std": 0.05, "success_bonus": 5.0,
               "frame_stack": 1, "image_size": 128, "proposal_margin": 0.0},
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything `koi-sb3 train` needs; saved as config.json in the run directory."""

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
    not move with the task variation: koi_sb3.features.relative_state) | auto (the suite's choice: relative for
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
    augmentation_pad: int = 4
    """DrQ's random shift of pixel batches, in pixels (0 turns it off)."""
    method: str = "koi"
    """koi | rot (uniform marginal) | bc (no fine-tuning) | koi-no-mcm | koi-no-sdm | koi-no-both."""
    steps: int = 20_000
    """Online env steps of fine-tuning."""
    seed: int = 0
    """Seed of the networks, exploration noise and replay sampling."""
    task_seed: int = 0
    """Seed of the Meta-World task variations (object and goal positions)."""
    protocol: str = "paper"
    """The preset the run's protocol fields came from: paper | fixed-variation (Meta-World) | native (see
    PROTOCOLS)."""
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
    first success to the end) | auto (the suite's choice: full for
    Meta-World, the suite's own recording elsewhere)."""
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
    """Marginal preset: public-code (variances, uniform floor), paper (std devs, no floor) or held-goal (public-code
    with the goal's amplitude spread over the held goal; not the paper's, see koi_sb3.keystates.marginal)."""
    features: Features = "relative"
    """OT features: relative (Meta-World positions relative to the object and goal, z-scored on the demos: see
    koi_sb3.features.RelativeMetaWorldFeatures) | standardized (the 39 values z-scored) | raw observations."""
    feature_min_std: float = 0.05
    """Floor of the standardiser's per-dimension std (observation units)."""
    reward_target: float = 10.0
    """The first episode's rewards are scaled to sum to -reward_target."""
    reward_scale_episodes: int = 1
    """With k > 1 the scale makes the median of the first k episodes' OT sums -reward_target, in place of the first
    episode's alone (the public code's rule, 1); k episodes must fit in learning_starts. Not in the public code."""
    bc_steps: int = 50_000
    """Behaviour-cloning gradient steps before fine-tuning (the paper's 50,000)."""
    bc_batch_size: int = 256
    """Batch size of BC pretraining."""
    bc_learning_rate: float = 1e-4
    """Learning rate of BC pretraining."""
    bc_weight_mode: BCWeightMode = "qfilter"
    """lam of the BC regulariser: qfilter (the paper, public code) | linear (linear(1, 0.1, 20000)) | constant | off."""
    bc_alpha: float = 0.03
    """Weight alpha of the BC regulariser."""
    net: NetShape = "sb3"
    """Network shape: sb3 (plain MLP) | public-code (Linear-LayerNorm-Tanh trunk to 50 features first)."""
    net_arch: tuple[int, ...] = (256, 256)
    """Hidden layers of actor and critics (the paper: 1024, 1024)."""
    n_critics: int = 2
    """Q heads; the target takes their min (the public code: 2)."""
    learning_rate: float = 1e-4
    """Adam learning rate of actor and critics."""
    buffer_size: int = 150_000
    """Replay buffer size."""
    batch_size: int = 256
    """Mini-batch size."""
    learning_starts: int = 6000
    """Env steps before the first update (the public code's 6,000; the policy acts from the start)."""
    train_freq: int = 2
    """One update every this many env steps."""
    n_steps: int = 3
    """n-step returns."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 0.01
    """Soft-update rate of the targets."""
    exploration_std: float = 0.1
    """Std of the Gaussian exploration noise."""
    success_bonus: float = 0.0
    """Added to every step's reward of an episode that ends in success (the paper's LIBERO setting: 5)."""
    target_policy_noise: float = 0.1
    """Std of the noise on the critic target's next action (target-policy smoothing; 0 turns it off)."""
    target_noise_clip: float = 0.3
    """Clip of that noise (the public code's 0.3)."""
    diagnostics_every: int = 5000
    """Env steps between the diag/* records (critic against returns; 0 turns them off)."""
    critic_layer_norm: bool | Literal["auto"] = "auto"
    """LayerNorm after every hidden layer of the Q heads (RLPD; not in the public code): true | false | auto (the
    suite's choice: on for Meta-World state runs since session 13, docs/benchmarks.md; off elsewhere)."""
    demo_batch_fraction: float | Literal["auto"] = "auto"
    """Share of each update's batch taken from the demo's own transitions (RLPD; the public code: 0), in [0, 1) |
    auto (the suite's choice: 0.5 for Meta-World state runs since session 13; 0 elsewhere, and always for pixels,
    whose learned reward has no demo rewards to mix in)."""
    bc_on_replay: bool = False
    """Also pull the actor toward the frozen BC policy on replay states, weighted by lam (not in the public code)."""
    bc_proposals: bool = True
    """Act, evaluate and bootstrap with whichever of pi(s) and the frozen BC policy's action the critic rates
    higher (IBRL; not in the public code: docs/benchmarks.md has the measured reason)."""
    proposal_margin: float | Literal["calibrated"] = "calibrated"
    """How far Q(s, pi(s)) must exceed Q(s, pi_bc(s)) before the actor's proposal acts (bc_proposals): a number
    (0: IBRL's rule), or calibrated (the critic's measured excess overestimation of the actor's executed choices
    over BC's, on the last proposal_margin_episodes episodes; not in IBRL or the public code; the Meta-World
    default since session 11, 0 in the other presets, where it was not measured)."""
    proposal_margin_episodes: int = 20
    """Episodes in the calibrated margin's window (1-20)."""
    margin_floor: MarginFloor = "none"
    """none | bc-gap: the calibrated margin at least the critic's mean overrating of BC's own executed steps
    (its measured error on the actions it has seen the outcome of; not in IBRL or the public code)."""
    margin_probe_every: int = 4
    """With the calibrated margin, every k-th training episode is a probe, played as margin_probes says, so the
    actor's choices keep being measured while the margin would shut them out (0: never)."""
    margin_probes: MarginProbes | Literal["auto"] = "auto"
    """ibrl | pure | auto: the margin's probe episodes act with IBRL's rule and the margin is measured on every
    episode (ibrl), or each probe is played by one proposal alone, the actor's and BC's in turn, and the margin is
    measured on the probes alone (pure; not in IBRL or the public code); auto: pure for state observations with
    the calibrated margin (the Meta-World default since session 26, docs/benchmarks.md), ibrl otherwise."""
    gradient_steps: int = 1
    """Updates per train_freq env steps (RLPD raises it; the public code: 1)."""
    critic_warmup_steps: int = 0
    """Env steps after learning_starts with critic-only updates (not in the paper)."""
    conservative_weight: float = 0.0
    """CQL-style term w * (Q(s, pi(s)) - Q(s, a)) in the critic loss: Q down at the actor's own actions, up at the
    actions taken (not in the public code; docs/benchmarks.md)."""
    noiseless_episode_every: int = 0
    """Every k-th training episode without exploration noise: the replay data then holds what the evaluated policy
    does (not in the public code; 0 turns it off)."""
    return_gate: int = 0
    """Window of noiseless episodes of the proposals policy whose mean OT return must beat BC's (the noiseless
    episodes before learning_starts), beyond noise, before the actor's proposals act and are evaluated; BC acts
    until then (needs bc_proposals and noiseless_episode_every; not in the public code; 0 turns it off)."""
    return_gate_z: float = 1.0
    """How many standard errors of the difference of the two mean returns the probes must beat BC's by."""
    conservative_form: ConservativeForm = "cql"
    """cql | cal-ql (the term's Q(s, pi(s)) floored at the data's Monte-Carlo return from s, so the values stay on
    the returns' scale)."""
    bc_loss_form: BCLossForm = "gaussian-nll"
    """BC term: gaussian-nll (public code) or norm (the paper's ||a_d - pi(s_d)||)."""
    precision: Precision = "fp32"
    """fp32 | bf16 (autocast of the networks' forward passes in updates; fp32 weights and losses) | auto (bf16 only
    where the device has native bf16); config.json's resolved_precision says which one ran."""
    device: str = "auto"
    """Torch device of the networks: auto (CUDA when there is one) | cpu | cuda | cuda:N."""
    torch_threads: int = 0
    """Torch CPU threads; 0 (auto): one for state observations (their small networks lose more to a second
    thread's waits than they gain; docs/benchmarks.md, "The quickstart's budget, and one thread for state runs"),
    torch's default (a thread per core) for pixels; config.json's resolved_torch_threads says which ran. Use 1
    per process for parallel runs."""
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
    256x256 networks), so the run can be probed afterwards where it dipped (benchmarks/critic_probe.py --model)."""

    def __post_init__(self) -> None:
        check_choice("method", self.method, tuple(METHODS))
        if self.demo_batch_fraction != "auto" and not 0.0 <= self.demo_batch_fraction < 1.0:
            raise ValueError(f"`demo_batch_fraction` must be in [0, 1) or auto, got {self.demo_batch_fraction!r}")
        check_choice("semantic source", self.semantic, SEMANTIC_SOURCES)
        if self.motion is not None:
            check_choice("motion source", self.motion, MOTION_SOURCES)
        check_choice("features", self.features, FEATURES)
        check_choice("protocol", self.protocol, tuple(PROTOCOLS))
        check_choice("net", self.net, NETWORKS)
        check_choice("conservative_form", self.conservative_form, CONSERVATIVE_FORMS)
        check_choice("margin_floor", self.margin_floor, MARGIN_FLOORS)
        if self.margin_floor != "none" and self.proposal_margin != "calibrated":
            raise ValueError(f"margin_floor={self.margin_floor} floors the calibrated margin: it needs "
                             f"proposal_margin=calibrated, got {self.proposal_margin!r}")
        check_choice("margin_probes", self.margin_probes, ("auto", *MARGIN_PROBES))
        if self.margin_probes == "pure" and not (self.proposal_margin == "calibrated" and self.margin_probe_every):
            raise ValueError("margin_probes=pure measures the calibrated margin on its probe episodes: it needs "
                             f"proposal_margin=calibrated and margin_probe_every >= 1, got {self.proposal_margin!r} "
                             f"and {self.margin_probe_every}")
        if self.reward_scale_episodes < 1:
            raise ValueError(f"`reward_scale_episodes` must be >= 1, got {self.reward_scale_episodes}")
        if self.reward_scale_episodes > 1 and self.obs != "state":
            raise ValueError(f"reward_scale_episodes={self.reward_scale_episodes} rescales the reward wrapper's "
                             f"episodes; obs={self.obs} learns its reward: leave it at 1")
        if self.reward_scale_episodes > 1 and self.max_episode_steps is not None \
                and self.reward_scale_episodes * self.max_episode_steps > self.learning_starts:
            raise ValueError(f"reward_scale_episodes={self.reward_scale_episodes} episodes of {self.max_episode_steps} "
                             f"steps do not end before learning_starts={self.learning_starts}: the first updates "
                             "would see rewards at a scale still moving; lower it or raise learning_starts")
        check_choice("obs", self.obs, OBSERVATION_MODES)
        check_choice("policy_inputs", self.policy_inputs, POLICY_INPUTS)
        check_choice("demo_length", self.demo_length, DEMO_LENGTHS)
        if self.policy_inputs == "relative" and self.obs != "state":
            raise ValueError(f"policy_inputs={self.policy_inputs} maps state observations; obs={self.obs} has "
                             "pixels: use policy_inputs=observation")
        check_choice("pixel_reward_features", self.pixel_reward_features, PIXEL_REWARD_FEATURES)
        if self.augmentation_pad < 0:
            raise ValueError(f"`augmentation_pad` must be >= 0, got {self.augmentation_pad}")
        check_choice("bc_weight_mode", self.bc_weight_mode, BC_WEIGHT_MODES)
        check_choice("bc_loss_form", self.bc_loss_form, BC_LOSS_FORMS)
        check_choice("precision", self.precision, PRECISIONS)
        check_choice("marginal preset", self.marginal, MARGINAL_PRESETS)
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
                     "batch_size", "buffer_size", "train_freq", "n_steps", "action_repeat",
                     "gradient_steps", "frame_stack", "image_size", "reward_refresh_steps", "torch_threads"):
            minimum = 0 if name in ("steps", "bc_steps", "torch_threads") else 1
            if getattr(self, name) < minimum:
                raise ValueError(f"`{name}` must be >= {minimum}, got {getattr(self, name)}")

    def margin_probe_mode(self) -> Literal["ibrl", "pure"]:
        """What the calibrated margin's probe episodes play: ``margin_probes`` with ``auto`` resolved.

        Example:
            >>> TrainConfig().margin_probe_mode(), TrainConfig(obs="pixels").margin_probe_mode()
            ('pure', 'ibrl')
        """
        if self.margin_probes != "auto":
            return self.margin_probes
        calibrated = self.proposal_margin == "calibrated" and self.margin_probe_every >= 1
        return "pure" if calibrated and self.obs == "state" else "ibrl"

    def torch_thread_count(self) -> int | None:
        """The threads to give torch, or None to keep its default (``torch_threads`` 0 with pixels).

        Example:
            >>> TrainConfig().torch_thread_count(), TrainConfig(obs="pixels").torch_thread_count()
            (1, None)
        """
        from koi_sb3.precision import resolve_torch_threads

        return resolve_torch_threads(self.torch_threads, pixels=self.obs != "state")

    def key_state_recipe(self) -> tuple[str | None, MotionSource]:
        """(semantic source or None for the uniform marginal, motion source) for this method."""
        semantic, motion = METHODS[self.method]
        if semantic == "task":
            semantic = self.semantic
        if semantic is None:
            return None, "none"
        return semantic, self.motion or motion

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        return {key: list(value) if isinstance(value, tuple) else value for key, value in data.items()}


def config_for_protocol(protocol: str, **values: Any) -> TrainConfig:
    """A config with a protocol preset's fields, then ``values`` on top.

    Example:
        >>> config_for_protocol("fixed-variation", steps=100).task_variation
        0
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    return TrainConfig(protocol=protocol, **{**PROTOCOLS[protocol], **values})


def config_from_json(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a config from config.json (extra keys such as versions are ignored)."""
    known = {f.name for f in fields(TrainConfig)}
    values: dict[str, Any] = {key: tuple(value) if isinstance(value, list) else value for key, value in data.items()
              if key in known}
    if "protocol" not in data:
        # Written before protocols existed: that code had the fixed variation and no target smoothing.
        values = {**PROTOCOLS["fixed-variation"], "target_policy_noise": 0.0, "protocol": "fixed-variation",
                  **values}
    # Written before these fields existed: the code then had the defaults of the time.
    values = {"bc_proposals": False, "features": "standardized", "proposal_margin": 0.0, "margin_probes": "ibrl",
              "policy_inputs": "observation", "demo_length": "cut", "critic_layer_norm": False,
              "demo_batch_fraction": 0.0, **values}
    return TrainConfig(**values)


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
    hints = typing.get_type_hints(TrainConfig)
    if key not in hints:
        raise ValueError(f"unknown config field `{key}`; the fields are: {', '.join(sorted(hints))}")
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

"""BC proposals (IBRL): the frozen BC policy proposes an action beside the actor's, and the critic picks.

:class:`BCProposals` is the one component of :class:`koi_sb3.KOIDDPG` that decides which action
acts, which value a target bootstraps, and what the finished episodes say about the critic. Its
``mode`` is the learner setting ``proposals``:

* ``off``: the actor acts (the public code).
* ``ibrl``: per state, whichever of ``pi(s)`` and ``pi_bc(s)`` has the larger Q (min over heads),
  when acting, evaluating and bootstrapping (Hu et al. 2023).
* ``calibrated``: the actor's proposal must beat BC's by a margin, the critic's measured excess
  overrating of the actor's executed choices over BC's (:meth:`BCProposals.calibrate`). Every
  ``PROBE_EVERY``-th training episode is a probe played by one proposal alone, the actor's and BC's
  in turn, and the margin is measured on the probes, so each step's return is that of the policy
  that chose its action.
* ``calibrated-mixed``: the same margin, with probes played by IBRL's rule and the margin measured
  on every episode of the window.

Example:
    >>> proposals = BCProposals("calibrated")
    >>> proposals.enabled, proposals.calibrated, [proposals.probe_episode(k) for k in range(8)]
    (True, True, [False, False, False, True, False, False, False, True])
    >>> [proposals.pure_proposal(k, acting=True) for k in (3, 7)]  # the actor's probe, then BC's
    [0, 1]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from koi_sb3.choices import PROPOSAL_MODES, ProposalMode, check_choice

__all__ = ["BCProposals"]

# Two batches of actions rated by the critic for the same states: (Q at the first, Q at the second), (B, 1) each.
RateBoth = Callable[[Any, th.Tensor, th.Tensor], tuple[th.Tensor, th.Tensor]]


class BCProposals:
    """The proposals mechanism of one learner: its mode, the margin in use and what each executed step chose.

    ``chosen`` has one code per replay slot: 1 where BC's proposal acted, 0 the actor's, 3 and 2 the
    same in a pure probe, -1 where no choice was made (the two proposals were the same action, as
    before the actor's first update). Like the buffer's other per-slot records it is not saved with
    the model; a resumed run refills it.
    """

    PROBE_EVERY = 4
    """Every k-th training episode is a probe (calibrated modes)."""
    WINDOW = 20
    """Episodes the margin is measured on (the replay buffer's record of recent episodes)."""

    def __init__(self, mode: ProposalMode = "calibrated") -> None:
        check_choice("proposals", mode, PROPOSAL_MODES)
        self.mode: ProposalMode = mode
        self.margin = 0.0  # a measured margin starts at IBRL's 0
        self.record: dict[str, float] = {}
        self.chosen = np.zeros((0, 1), dtype=np.int8)
        self.last_choice: np.ndarray | None = None  # (n_envs,) while acting: the codes of the step being taken
        self.acting = False

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    @property
    def calibrated(self) -> bool:
        return self.mode in ("calibrated", "calibrated-mixed")

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "chosen": np.zeros((0, 1), dtype=np.int8), "last_choice": None, "acting": False}

    def attach(self, buffer_size: int, n_envs: int) -> None:
        """Size the per-slot record for a replay buffer (all slots unknown)."""
        self.chosen = np.full((buffer_size, n_envs), -1, dtype=np.int8)

    def probe_episode(self, episode_num: int) -> bool:
        """Whether the episode being played (SB3's ``_episode_num`` episodes have finished) is a probe."""
        return self.calibrated and (episode_num + 1) % self.PROBE_EVERY == 0

    def pure_proposal(self, episode_num: int, acting: bool) -> int | None:
        """In a pure probe being played, the proposal that plays it: 0 the actor (odd-numbered probes), 1 BC
        (even-numbered); None in any other episode, and when not acting."""
        if not (acting and self.mode == "calibrated" and self.probe_episode(episode_num)):
            return None
        return 0 if (episode_num + 1) // self.PROBE_EVERY % 2 else 1

    def choose(self, observations: Any, actions: th.Tensor, bc_actions: th.Tensor, rate_both: RateBoth,
               episode_num: int) -> th.Tensor:
        """The actions that act, ``(B, act_dim)``: per state ``pi_bc(s)`` where the critic rates it above ``pi(s)``
        less the margin (no margin in a mixed probe, one proposal alone in a pure probe)."""
        # Until the actor's first update it is BC's copy: its proposal is BC's, so no choice was made and
        # the step says nothing about the critic's error on either (the calibration leaves it out).
        same = (actions == bc_actions).all(dim=1)
        calibrating = self.acting and self.calibrated
        if bool(same.all()):  # one action whichever is chosen (the seed steps): the critic is not asked
            if calibrating:
                self.last_choice = np.full(len(actions), -1, dtype=np.int8)
            return actions
        pure = self.pure_proposal(episode_num, self.acting)
        if pure is not None:
            use_bc = th.full((len(actions), 1), pure == 1, dtype=th.bool, device=actions.device)
        else:
            margin = 0.0 if self.acting and self.probe_episode(episode_num) else self.margin
            q_bc, q_policy = rate_both(observations, bc_actions, actions)
            use_bc = q_bc + margin > q_policy
        if calibrating:
            choice = use_bc[:, 0].to(th.int8) + (0 if pure is None else 2)
            self.last_choice = th.where(same, -1, choice).cpu().numpy()
        return th.where(use_bc, bc_actions, actions)

    def bootstrap(self, values: th.Tensor, bc_values: th.Tensor) -> th.Tensor:
        """The target's value of the action that would act: BC's where it beats the actor's less the margin."""
        return th.where(bc_values + self.margin > values, bc_values, values)

    def stored(self, row: int) -> None:
        """The step just stored in replay slot ``row`` (calibrated modes keep what it chose)."""
        if self.calibrated:
            self.chosen[row] = -1 if self.last_choice is None else self.last_choice

    def calibrate(self, model: Any, min_steps: int = 50) -> float:
        """Measure the margin on the last ``WINDOW`` episodes of ``model``'s replay buffer.

        For each executed step ``t`` of those episodes, the critic's gap ``Q(s_t, a_t) - R_t``, with ``R_t``
        the discounted return to the episode's end plus ``gamma^(T - t)`` times the value (at the action
        that would act) of the state a time-limited episode stopped in, since the critic bootstraps there.
        The margin is the mean gap on the steps where the actor's proposal acted less the mean gap on
        those where BC's did (steps without a choice count for neither), floored at 0; it stays as it was
        while either has fewer than ``min_steps`` steps in the window. In ``calibrated`` mode only the
        steps of the window's pure probes count, the actor's probes for the actor and BC's for BC.
        ``record`` (logged as ``proposals/*``) keeps ``margin``, ``gap_actor``, ``gap_bc`` and
        ``actor_share``, the share of the window's steps with a choice where the actor's proposal acted.
        """
        buffer = model.replay_buffer
        actor_kind, bc_kind = (2, 3) if self.mode == "calibrated" else (0, 1)
        gaps: dict[int, list[np.ndarray]] = {actor_kind: [], bc_kind: []}
        acted: list[np.ndarray] = []
        with th.no_grad():
            for episode in buffer.recent_episodes(self.WINDOW):
                rows = np.asarray(episode.rows)
                columns = np.full(len(rows), episode.env_index)
                chosen = self.chosen[rows, columns]
                if not (chosen >= 0).any():
                    continue
                gap = self._episode_gaps(model, rows, columns)
                for kind in gaps:
                    gaps[kind].append(gap[chosen == kind])
                acted.append(chosen[chosen >= 0])
        actor, bc = (np.concatenate(gaps[kind]) if gaps[kind] else np.zeros(0) for kind in (actor_kind, bc_kind))
        choices = np.concatenate(acted) if acted else np.zeros(0, dtype=np.int8)
        record = {"actor_share": float((choices % 2 == 0).mean()) if len(choices) else 0.0}  # on every step
        if len(actor) >= min_steps and len(bc) >= min_steps:
            record.update(gap_actor=float(actor.mean()), gap_bc=float(bc.mean()))
            self.margin = max(0.0, record["gap_actor"] - record["gap_bc"])
        self.record = {**record, "margin": self.margin}
        return self.margin

    @staticmethod
    def _episode_gaps(model: Any, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """``Q(s_t, a_t) - R_t`` over one stored episode's steps (see :meth:`calibrate`)."""
        buffer = model.replay_buffer
        observations = model._observations_tensor(buffer.observations_at(rows, columns))
        taken = th.as_tensor(buffer.actions[rows, columns], dtype=th.float32, device=model.device)
        q = model._q(observations, taken)[:, 0].cpu().numpy()
        returns = buffer.returns_to_go_at(rows, columns)[:, 0].astype(np.float64)
        end, column = rows[-1], columns[0]
        if not buffer.dones[end, column] or buffer.timeouts[end, column]:
            last = model._observations_tensor(buffer.next_observations_at(rows[-1:], columns[-1:]))
            end_value = float(model._q(last, model.select_actions(last))[0, 0])
            returns += model.gamma ** (len(rows) - np.arange(len(rows))) * end_value
        return q - returns

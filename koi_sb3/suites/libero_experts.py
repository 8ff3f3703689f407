"""Scripted pick-and-place experts for LIBERO-Goal tasks, and the subgoal flags of those tasks.

An expert is a state machine on the object's and the target's poses, acting with LIBERO's
OSC_POSE controller (position deltas of up to 5 cm per step, yaw, gripper): above the grasp
point, descend, close, lift, carry above the target, lower, open. The bowl is taken by the
rim on the robot-facing side with the gripper turned 90 degrees (grasping it from the side
that faces away leaves the arm stretched to a singularity above the plate); the wine bottle
by its neck from above.

Example:
    >>> spec = TASK_SPECS["put_the_bowl_on_the_plate"]
    >>> spec.obj, spec.target_obj
    ('akita_black_bowl_1', 'plate_1')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["TASK_SPECS", "PickPlaceExpert", "PickPlaceSpec", "subgoal_flags"]


@dataclass(frozen=True)
class PickPlaceSpec:
    """Where to grasp ``obj`` and where to put it: on ``target_obj`` or at the site ``target_site``."""

    obj: str
    target_obj: str | None = None
    target_site: str | None = None
    grasp_offset: tuple[float, float, float] = (-0.055, 0.0, 0.025)  # from the object's origin, metres
    yaw: float = np.pi / 2  # gripper rotation about the vertical before the grasp
    carry_height: float = 0.16  # of the object above the target while carrying
    release_height: float = 0.05  # of the object above the target when the gripper opens


TASK_SPECS: dict[str, PickPlaceSpec] = {
    "put_the_bowl_on_the_plate": PickPlaceSpec("akita_black_bowl_1", target_obj="plate_1"),
    "put_the_bowl_on_the_stove": PickPlaceSpec("akita_black_bowl_1", target_site="flat_stove_1_cook_region"),
    # The bottle by its neck from above: 12.5 cm above its base the fingers close on the neck with the palm
    # just clear of its top (lower, the palm lands on the bottle's top and the hand stops there).
    "put_the_wine_bottle_on_top_of_the_cabinet": PickPlaceSpec("wine_bottle_1",
                                                               target_site="wooden_cabinet_1_top_side",
                                                               grasp_offset=(0.0, 0.0, 0.125), yaw=0.0,
                                                               carry_height=0.08, release_height=0.02),
}


def _yaw(quaternion_xyzw: np.ndarray) -> float:
    x, y, z, w = (float(v) for v in quaternion_xyzw)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def target_position(env: Any, spec: PickPlaceSpec, observation: dict[str, np.ndarray]) -> np.ndarray:
    """The target's position: the target object's, or the site's in the live simulation."""
    if spec.target_obj is not None:
        return np.asarray(observation[f"{spec.target_obj}_pos"], dtype=np.float64)
    sim = env.sim  # robosuite makes a new simulation at every hard reset: read it now
    return np.array(sim.data.site_xpos[sim.model.site_name2id(spec.target_site)], dtype=np.float64)


def subgoal_flags(env: Any, spec: PickPlaceSpec, observation: dict[str, np.ndarray],
                  start_height: float) -> dict[str, float]:
    """``grasped`` (the object is held 2 cm above where it started) and ``above_target`` (within 3 cm
    of the target horizontally, held above it): the BDDL goal's preconditions, for key states."""
    obj = np.asarray(observation[f"{spec.obj}_pos"])
    target = target_position(env, spec, observation)
    closed = float(np.abs(observation["robot0_gripper_qpos"]).sum()) < 0.07
    grasped = closed and obj[2] > start_height + 0.02
    above = grasped and float(np.linalg.norm((obj - target)[:2])) < 0.03
    return {"grasped": float(grasped), "above_target": float(above)}


class PickPlaceExpert:
    """``observation dict -> action (7,)`` for one episode; make a new one (or :meth:`reset`) per episode."""

    def __init__(self, spec: PickPlaceSpec, env: Any) -> None:
        self.spec, self.env = spec, env
        self.reset()

    def reset(self) -> None:
        self.phase, self.since, self.t = "above", 0, 0
        self.start_yaw: float | None = None

    def __call__(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        spec = self.spec
        eef = np.asarray(observation["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(observation[f"{spec.obj}_pos"], dtype=np.float64)
        goal = target_position(self.env, spec, observation)
        yaw = _yaw(observation["robot0_eef_quat"])
        start_yaw = yaw if self.start_yaw is None else self.start_yaw
        self.start_yaw = start_yaw
        yaw_error = (start_yaw + spec.yaw - yaw + np.pi) % (2 * np.pi) - np.pi
        grasp = obj + np.asarray(spec.grasp_offset)
        hold = eef - obj
        gripper = 1.0
        if self.phase == "above":
            target, gripper = grasp + np.array([0.0, 0.0, 0.08]), -1.0
            if np.linalg.norm(target - eef) < 0.02 and abs(yaw_error) < 0.1:
                self.phase = "descend"
        elif self.phase == "descend":
            target, gripper = grasp, -1.0
            if abs(target[2] - eef[2]) < 0.01 and np.linalg.norm((target - eef)[:2]) < 0.01:
                self.phase, self.since = "close", self.t
        elif self.phase == "close":
            target = grasp
            if self.t - self.since > 12:  # the fingers take about 12 steps to close on the rim
                self.phase = "lift"
        elif self.phase == "lift":
            target = np.array([eef[0], eef[1], goal[2] + spec.carry_height + hold[2]])
            if eef[2] > target[2] - 0.03:
                self.phase = "carry"
        elif self.phase == "carry":
            target = goal + hold
            target[2] = goal[2] + spec.carry_height + hold[2]
            if np.linalg.norm((target - eef)[:2]) < 0.015:
                self.phase = "lower"
        elif self.phase == "lower":
            target = goal + hold
            target[2] = goal[2] + spec.release_height + hold[2]
            if eef[2] < target[2] + 0.015:
                self.phase, self.since = "open", self.t
        else:  # open, then back off upwards
            target, gripper = eef + np.array([0.0, 0.0, 0.02 if self.t - self.since > 6 else 0.0]), -1.0
        self.t += 1
        action = np.zeros(7)
        action[:3] = np.clip((target - eef) / 0.05 * 1.5, -1.0, 1.0)
        action[5] = np.clip(yaw_error / 0.5 * 1.5, -1.0, 1.0)
        action[6] = gripper
        return action.astype(np.float32)

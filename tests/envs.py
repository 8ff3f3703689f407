"""Small envs written for the tests."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from koi_sb3.demos import Demonstration


class ContinuousCartPole(gym.Env[np.ndarray, np.ndarray]):
    """CartPole with a continuous force in [-1, 1] (scaled to +-10 N).

    Terminates when the pole falls (|angle| > 12 degrees) or the cart leaves
    the track; ``max_steps`` truncates. ``info["is_success"]`` is true on the
    final step of an episode that reached ``max_steps`` upright, and
    ``info["centred"]`` flags |x| < 0.05.
    """

    metadata = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, max_steps: int = 50, start_noise: float = 0.05, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.start_noise = start_noise
        high = np.array([4.8, np.inf, 0.42, np.inf], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state = np.zeros(4)
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-self.start_noise, self.start_noise, size=4)
        self.steps = 0
        return self.state.astype(np.float32), {}

    def step(self, action: np.ndarray):
        force = 10.0 * float(np.clip(np.asarray(action).reshape(-1)[0], -1.0, 1.0))
        x, x_dot, theta, theta_dot = self.state
        gravity, masscart, masspole, length, tau = 9.8, 1.0, 0.1, 0.5, 0.02
        total_mass = masscart + masspole
        cos, sin = np.cos(theta), np.sin(theta)
        temp = (force + masspole * length * theta_dot**2 * sin) / total_mass
        theta_acc = (gravity * sin - cos * temp) / (length * (4.0 / 3.0 - masspole * cos**2 / total_mass))
        x_acc = temp - masspole * length * theta_acc * cos / total_mass
        self.state = np.array([x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot,
                               theta_dot + tau * theta_acc])
        self.steps += 1
        terminated = bool(abs(self.state[0]) > 2.4 or abs(self.state[2]) > 0.2095)
        truncated = self.steps >= self.max_steps and not terminated
        info = {"centred": bool(abs(self.state[0]) < 0.05), "is_success": truncated}
        return self.state.astype(np.float32), 1.0, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """A 64x64 picture: the cart as a white column at its position on the track."""
        if self.render_mode != "rgb_array":
            return None
        image = np.zeros((64, 64, 3), dtype=np.uint8)
        column = int(np.clip((self.state[0] + 2.4) / 4.8 * 63, 0, 63))
        image[:, column] = 255
        return image


def expert_action(observation: np.ndarray) -> np.ndarray:
    """A PD controller that keeps the pole up and the cart near the centre."""
    x, x_dot, theta, theta_dot = observation
    force = 1.0 * x + 1.5 * x_dot + 18.0 * theta + 3.0 * theta_dot
    return np.clip(np.array([force / 10.0]), -1.0, 1.0).astype(np.float32)


def record_demo(env: gym.Env, seed: int = 0, policy=expert_action) -> Demonstration:
    """Roll out ``policy`` for one episode and return it as a Demonstration."""
    observation, _ = env.reset(seed=seed)
    observations, actions, centred = [observation], [], []
    done = False
    while not done:
        action = policy(observation)
        observation, _, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        centred.append(info["centred"])
        done = terminated or truncated
    return Demonstration(np.array(observations, dtype=np.float64), np.array(actions, dtype=np.float64),
                         infos={"centred": np.array(centred)})


def pendulum_controller(observation: np.ndarray) -> np.ndarray:
    """A scripted Pendulum-v1 controller: pump energy while hanging, PD near the top (torque in [-2, 2])."""
    cos, sin, speed = (float(v) for v in observation)
    angle = np.arctan2(sin, cos)
    if cos > 0.8:
        torque = -10.0 * angle - 2.0 * speed
    else:
        energy = 0.5 * speed**2 + 10.0 * (cos - 1.0)  # 0 at the top
        torque = -np.sign(speed * energy) * 2.0 if speed else 1.0
    return np.clip(np.array([torque], dtype=np.float32), -2.0, 2.0)

"""SocialNav: a robot crosses a corridor, collects stars and keeps its distance from pedestrians.

A light, numpy-only re-creation of the Unity SocialNav task used in the SEQUEL paper's human study
(humans favour segments in which "the robot collects stars safely as it traverses the corridor").
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Colours of the top-down rendering (RGB).
_FLOOR = np.array([232, 232, 228], dtype=np.uint8)
_WALL = np.array([70, 70, 70], dtype=np.uint8)
_GOAL = np.array([190, 235, 190], dtype=np.uint8)
_PERSONAL_SPACE = np.array([250, 205, 205], dtype=np.uint8)
_PEDESTRIAN = np.array([200, 45, 45], dtype=np.uint8)
_STAR = np.array([245, 190, 0], dtype=np.uint8)
_ROBOT = np.array([30, 90, 220], dtype=np.uint8)


class SocialNavEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    Social navigation in a corridor: go from left to right, collect stars, respect pedestrians.

    The corridor spans ``x`` in ``[0, length]`` and ``y`` in ``[0, width]`` (metres). The robot (a disc of
    radius ``robot_radius``) starts at ``x = 0.5`` with a random ``y`` and is driven by a velocity command:
    the action in ``[-1, 1]^2`` is rescaled to norm at most 1 and multiplied by ``max_speed``. Pedestrians are
    discs that walk in straight lines at a constant speed and bounce off the walls and the corridor's ends;
    they neither react to the robot nor block it: a robot overlapping a pedestrian is in collision, and
    is penalised for every step it stays so. A robot that would leave the corridor is held at the wall.
    Given the seed and the actions, everything is deterministic.

    Observation (float32, dimension ``4 + 3 * n_observed_stars + 4 * n_pedestrians``, 25 by default):

    - ``[0:2]`` robot position ``(x, y)``,
    - ``[2:4]`` robot velocity (the commanded one, after clipping),
    - then, for the ``n_observed_stars`` nearest uncollected stars (nearest first): ``(dx, dy, 1)``,
      relative position and a presence flag; missing stars are padded with ``(0, 0, 0)``,
    - then, for every pedestrian (nearest first): ``(dx, dy, vx, vy)``, relative position and velocity.

    Default reward, per step (each term is also reported in ``info["reward_components"]``, and they sum
    to the reward):

    - ``stars``: ``+star_reward`` for each star collected this step (robot and star discs touch),
    - ``progress``: ``progress_weight * (x_t - x_{t-1})``, progress along the corridor in metres,
    - ``collision``: ``-collision_penalty`` per pedestrian overlapping the robot, and once more
      if the robot pushed against a wall,
    - ``discomfort``: ``-discomfort_weight * sum_i clip(1 - gap_i / personal_space, 0, 1)``, where
      ``gap_i`` is the distance between the robot's and pedestrian ``i``'s edges: a linear penalty
      for intruding into a pedestrian's personal space, reaching ``discomfort_weight`` at contact.

    The episode terminates, with ``info["is_success"] = True``, when the robot reaches ``x >= length - 0.5``.
    There is no other termination; ``SocialNav-v0`` (see :func:`sb3_sequel.envs.register_envs`) truncates
    after 250 steps. Crossing takes at least 90 steps at the default ``max_speed``. Besides
    ``reward_components`` and ``is_success``, ``info`` holds ``stars_collected`` (this episode so far),
    ``pedestrian_collisions`` (this step) and ``wall_collision``.

    :param n_pedestrians: number of pedestrians, in ``[0, 10]``
    :param n_stars: number of stars, placed one per equal-length stretch of the corridor, in ``[0, 20]``
    :param n_observed_stars: how many of the nearest uncollected stars the observation holds, in ``[1, 20]``
    :param personal_space: width in metres of the zone around a pedestrian's edge where the robot
        causes discomfort, in ``(0, 3]``
    :param max_speed: the robot's top speed in m/s, in ``(0, 5]``
    :param star_reward: reward for each collected star, ``>= 0``
    :param progress_weight: reward per metre of progress along the corridor, ``>= 0``
    :param collision_penalty: penalty per collision with a pedestrian or a wall, ``>= 0``
    :param discomfort_weight: penalty per step for a full intrusion into one personal space, ``>= 0``
    :param render_mode: ``None`` or ``"rgb_array"`` (a top-down ``(96, 320, 3)`` uint8 image, drawn with numpy)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    length = 10.0
    width = 3.0
    dt = 0.1
    robot_radius = 0.25
    pedestrian_radius = 0.25
    star_radius = 0.15
    pedestrian_speed_range = (0.3, 0.8)
    start_x = 0.5
    pixels_per_metre = 32

    def __init__(
        self,
        n_pedestrians: int = 3,
        n_stars: int = 5,
        n_observed_stars: int = 3,
        personal_space: float = 0.5,
        max_speed: float = 1.0,
        star_reward: float = 1.0,
        progress_weight: float = 1.0,
        collision_penalty: float = 0.5,
        discomfort_weight: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        _check_int("n_pedestrians", n_pedestrians, 0, 10)
        _check_int("n_stars", n_stars, 0, 20)
        _check_int("n_observed_stars", n_observed_stars, 1, 20)
        if not 0.0 < personal_space <= self.width:
            raise ValueError(f"personal_space must be in (0, {self.width}] metres, got {personal_space}.")
        if not 0.0 < max_speed <= 5.0:
            raise ValueError(f"max_speed must be in (0, 5] m/s, got {max_speed}.")
        for name, value in (
            ("star_reward", star_reward),
            ("progress_weight", progress_weight),
            ("collision_penalty", collision_penalty),
            ("discomfort_weight", discomfort_weight),
        ):
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}.")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}.")

        self.n_pedestrians = n_pedestrians
        self.n_stars = n_stars
        self.n_observed_stars = n_observed_stars
        self.personal_space = float(personal_space)
        self.max_speed = float(max_speed)
        self.star_reward = float(star_reward)
        self.progress_weight = float(progress_weight)
        self.collision_penalty = float(collision_penalty)
        self.discomfort_weight = float(discomfort_weight)
        self.render_mode = render_mode
        self.goal_x = self.length - 0.5

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        ped_speed = self.pedestrian_speed_range[1]
        low = np.concatenate(
            [
                [0.0, 0.0, -self.max_speed, -self.max_speed],
                np.tile([-self.length, -self.width, 0.0], n_observed_stars),
                np.tile([-self.length, -self.width, -ped_speed, -ped_speed], n_pedestrians),
            ]
        )
        high = np.concatenate(
            [
                [self.length, self.width, self.max_speed, self.max_speed],
                np.tile([self.length, self.width, 1.0], n_observed_stars),
                np.tile([self.length, self.width, ped_speed, ped_speed], n_pedestrians),
            ]
        )
        self._obs_low = low
        self._obs_high = high
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

        self._robot_pos = np.array([self.start_x, self.width / 2])
        self._robot_vel = np.zeros(2)
        self._ped_pos = np.zeros((n_pedestrians, 2))
        self._ped_vel = np.zeros((n_pedestrians, 2))
        self._star_pos = np.zeros((n_stars, 2))
        self._star_collected = np.zeros(n_stars, dtype=bool)
        self._n_collected = 0
        self._background: np.ndarray | None = None

    @property
    def render_state_size(self) -> int:
        """Length of the vector returned by :meth:`get_render_state`."""
        return 2 + 2 * self.n_pedestrians + 3 * self.n_stars

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        margin = 0.75
        self._robot_pos = np.array([self.start_x, rng.uniform(margin, self.width - margin)])
        self._robot_vel = np.zeros(2)

        # Pedestrians start ahead of the robot so that the first steps are never in contact.
        n = self.n_pedestrians
        r = self.pedestrian_radius
        self._ped_pos = np.column_stack([rng.uniform(2.5, self.length - r, n), rng.uniform(r, self.width - r, n)])
        heading = rng.uniform(0.0, 2.0 * np.pi, n)
        speed = rng.uniform(*self.pedestrian_speed_range, n)
        self._ped_vel = speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])

        # One star per equal stretch of [1.5, length - 1.5], so they are spread along the whole corridor.
        edges = np.linspace(1.5, self.length - 1.5, self.n_stars + 1)
        self._star_pos = np.column_stack(
            [rng.uniform(edges[:-1], edges[1:]), rng.uniform(0.4, self.width - 0.4, self.n_stars)]
        )
        self._star_collected = np.zeros(self.n_stars, dtype=bool)
        self._n_collected = 0
        return self._get_obs(), {"stars_collected": 0}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        norm = np.hypot(action[0], action[1])
        if norm > 1.0:
            action = action / norm
        self._robot_vel = action * self.max_speed
        x_before = self._robot_pos[0]

        self._move_pedestrians()

        target = self._robot_pos + self._robot_vel * self.dt
        r = self.robot_radius
        self._robot_pos = np.clip(target, [r, r], [self.length - r, self.width - r])
        hit_wall = bool(np.any(np.abs(self._robot_pos - target) > 1e-12))

        n_contacts, discomfort = 0, 0.0
        if self.n_pedestrians > 0:
            offset = self._robot_pos - self._ped_pos
            gap = np.hypot(offset[:, 0], offset[:, 1]) - (self.robot_radius + self.pedestrian_radius)
            n_contacts = int(np.count_nonzero(gap < 0.0))
            discomfort = float(np.clip(1.0 - gap / self.personal_space, 0.0, 1.0).sum())

        n_new_stars = 0
        if self.n_stars > 0:
            offset = self._star_pos - self._robot_pos
            reached = np.hypot(offset[:, 0], offset[:, 1]) <= self.robot_radius + self.star_radius
            new = reached & ~self._star_collected
            n_new_stars = int(new.sum())
            self._star_collected |= new
            self._n_collected += n_new_stars

        components = {
            "stars": self.star_reward * n_new_stars,
            "progress": self.progress_weight * float(self._robot_pos[0] - x_before),
            "collision": -self.collision_penalty * (n_contacts + int(hit_wall)),
            "discomfort": -self.discomfort_weight * discomfort,
        }
        reward = float(sum(components.values()))
        terminated = bool(self._robot_pos[0] >= self.goal_x)
        info = {
            "reward_components": components,
            "is_success": terminated,
            "stars_collected": self._n_collected,
            "pedestrian_collisions": n_contacts,
            "wall_collision": hit_wall,
        }
        return self._get_obs(), reward, terminated, False, info

    def _move_pedestrians(self) -> None:
        if self.n_pedestrians == 0:
            return
        r = self.pedestrian_radius
        low = np.array([r, r])
        high = np.array([self.length - r, self.width - r])
        pos = self._ped_pos + self._ped_vel * self.dt
        # Mirror whatever crossed a wall back inside and reverse that velocity component.
        below, above = pos < low, pos > high
        pos = np.where(below, 2.0 * low - pos, pos)
        pos = np.where(above, 2.0 * high - pos, pos)
        self._ped_vel = np.where(below | above, -self._ped_vel, self._ped_vel)
        self._ped_pos = np.clip(pos, low, high)

    def _get_obs(self) -> np.ndarray:
        obs = np.zeros(self._obs_low.shape)
        obs[0:2] = self._robot_pos
        obs[2:4] = self._robot_vel
        k = self.n_observed_stars
        if self.n_stars > 0:
            rel = self._star_pos - self._robot_pos
            dist = np.where(self._star_collected, np.inf, np.hypot(rel[:, 0], rel[:, 1]))
            nearest = np.argsort(dist, kind="stable")[:k]
            nearest = nearest[~self._star_collected[nearest]]
            stars = obs[4 : 4 + 3 * k].reshape(k, 3)
            stars[: len(nearest), :2] = rel[nearest]
            stars[: len(nearest), 2] = 1.0
        if self.n_pedestrians > 0:
            rel = self._ped_pos - self._robot_pos
            order = np.argsort(np.hypot(rel[:, 0], rel[:, 1]), kind="stable")
            peds = obs[4 + 3 * k :].reshape(self.n_pedestrians, 4)
            peds[:, :2] = rel[order]
            peds[:, 2:] = self._ped_vel[order]
        # States placed by set_render_state may lie outside the corridor; the observation stays in its space.
        return np.clip(obs, self._obs_low, self._obs_high).astype(np.float32)

    def get_render_state(self) -> np.ndarray:
        """
        Everything needed to draw the current scene, as one flat float64 vector.

        Layout: robot ``(x, y)``, pedestrian positions ``(x_0, y_0, x_1, y_1, ...)``, star positions
        ``(x_0, y_0, ...)``, star collected flags (1.0 collected, 0.0 not); length :attr:`render_state_size`.

        :return: a copy of the scene's state
        """
        return np.concatenate(
            [self._robot_pos, self._ped_pos.ravel(), self._star_pos.ravel(), self._star_collected.astype(np.float64)]
        )

    def set_render_state(self, state: np.ndarray) -> None:
        """
        Restore a scene recorded by :meth:`get_render_state`, so that :meth:`render` draws it.

        The positions and collected flags also become the simulation's state (pedestrian velocities are
        kept), so this is also the way to build a situation by hand, e.g. a robot next to a star.

        :param state: a vector of length :attr:`render_state_size`, laid out as in :meth:`get_render_state`
        """
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.render_state_size,):
            raise ValueError(
                f"state must have shape ({self.render_state_size},) for {self.n_pedestrians} pedestrians and "
                f"{self.n_stars} stars, got {state.shape}."
            )
        n, m = self.n_pedestrians, self.n_stars
        self._robot_pos = state[0:2].copy()
        self._ped_pos = state[2 : 2 + 2 * n].reshape(n, 2).copy()
        self._star_pos = state[2 + 2 * n : 2 + 2 * n + 2 * m].reshape(m, 2).copy()
        self._star_collected = state[2 + 2 * n + 2 * m :] > 0.5
        self._n_collected = int(self._star_collected.sum())

    def render(self) -> np.ndarray | None:
        """
        Draw the scene from above: an ``(H, W, 3)`` uint8 image, ``x`` to the right, ``y`` upwards.

        :return: the image when ``render_mode == "rgb_array"``, else ``None``
        """
        if self.render_mode is None:
            gym.logger.warn('render() was called without a render_mode; create the env with render_mode="rgb_array".')
            return None
        image = self._get_background().copy()
        for pos in self._ped_pos:
            self._draw_disc(image, pos, self.pedestrian_radius + self.personal_space, _PERSONAL_SPACE)
        for pos in self._star_pos[~self._star_collected]:
            self._draw_disc(image, pos, self.star_radius, _STAR)
        for pos in self._ped_pos:
            self._draw_disc(image, pos, self.pedestrian_radius, _PEDESTRIAN)
        self._draw_disc(image, self._robot_pos, self.robot_radius, _ROBOT)
        return image

    def _get_background(self) -> np.ndarray:
        if self._background is None:
            s = self.pixels_per_metre
            image = np.empty((round(self.width * s), round(self.length * s), 3), dtype=np.uint8)
            image[:] = _FLOOR
            image[:, round(self.goal_x * s) :] = _GOAL
            image[:2] = _WALL
            image[-2:] = _WALL
            self._background = image
        return self._background

    def _draw_disc(self, image: np.ndarray, pos: np.ndarray, radius: float, colour: np.ndarray) -> None:
        # Only the disc's bounding box is tested, in pixel units; rows grow downwards, y upwards.
        s = self.pixels_per_metre
        height, width = image.shape[:2]
        cx, cy, r = pos[0] * s, height - pos[1] * s, radius * s
        row0, row1 = max(int(cy - r), 0), min(int(cy + r) + 1, height)
        col0, col1 = max(int(cx - r), 0), min(int(cx + r) + 1, width)
        if row0 >= row1 or col0 >= col1:
            return
        rows = np.arange(row0, row1)[:, None] + 0.5 - cy
        cols = np.arange(col0, col1)[None, :] + 0.5 - cx
        image[row0:row1, col0:col1][rows**2 + cols**2 <= r**2] = colour


def _check_int(name: str, value: int, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}.")

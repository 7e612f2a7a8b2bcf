"""Segment rendering: render states recorded through the wrappers, re-rendered offscreen, written as looping clips."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_sequel  # noqa: F401 - registers SocialNav-v0
from sb3_sequel.render import (
    TIMELINE_ROWS,
    EpisodeLayout,
    FrameStoreRenderer,
    RecordFrames,
    RecordRenderState,
    SegmentRenderer,
    configure_headless_gl,
    read_clip,
    render_segment_clip,
    with_render_state,
)
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder, Segments
from sb3_sequel.wrapper import PreferenceRewardWrapper

configure_headless_gl()  # MUJOCO_GL=osmesa here (no display, no GPU), egl on GPU machines
SIZE = 64
LENGTH = 12


def scene(frames: np.ndarray) -> np.ndarray:
    """The frames without the timeline bar along the bottom."""
    return frames[..., :-TIMELINE_ROWS, :, :].astype(np.int16)


@pytest.fixture(scope="module")
def hopper() -> dict:
    """A Hopper-v5 segment recorded by PreferenceRewardWrapper + SegmentRecorder, and the live frames of those steps."""
    env = with_render_state(gym.make("Hopper-v5", render_mode="rgb_array", width=SIZE, height=SIZE))
    assert isinstance(env, RecordRenderState)
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: env]))
    buffer = SegmentBuffer(4, LENGTH, venv.flattener.obs_dim, venv.flattener.act_dim)
    venv.recorder = SegmentRecorder(1, buffer)
    venv.seed(3)
    venv.reset()
    rng = np.random.default_rng(0)
    live = []
    for _ in range(LENGTH):
        # Gentle actions: the hopper moves visibly but does not fall within the segment.
        venv.step(np.clip(rng.normal(0.0, 0.4, (1, 3)), -1, 1).astype(np.float32))
        live.append(env.render())
    assert len(buffer) == 1
    return {"segment": buffer.all(), "live": np.stack(live)}


def test_hopper_clip_has_one_frame_per_step_and_moves(hopper: dict, tmp_path) -> None:
    segment = hopper["segment"]
    assert segment.states is not None and segment.states.shape[:2] == (1, LENGTH)
    renderer = SegmentRenderer("Hopper-v5", width=SIZE, height=SIZE)
    path = render_segment_clip(renderer, segment, tmp_path / "hopper.webp")
    frames = read_clip(path)
    assert frames.shape == (LENGTH, SIZE, SIZE, 3)
    steps = np.abs(np.diff(scene(frames), axis=0)).mean(axis=(1, 2, 3))
    assert (steps > 0.05).all(), f"consecutive frames should differ: {steps}"
    assert np.abs(scene(frames[-1]) - scene(frames[0])).mean() > 0.5
    # Restoring qpos/qvel in a separate env draws what the training env showed at that step.
    direct = renderer(segment)
    assert np.abs(scene(direct) - scene(hopper["live"])).mean() < 1.0
    renderer.close()


def test_absorbing_steps_repeat_the_last_frame_dimmed(hopper: dict) -> None:
    states, mask = hopper["segment"].states[0], np.arange(LENGTH) < 8
    renderer = SegmentRenderer("Hopper-v5", width=SIZE, height=SIZE)
    frames = scene(renderer.render_states(states, mask))
    renderer.close()
    padding = frames[8:]
    assert (padding == padding[0]).all(), "every absorbing step shows the same 'episode ended' frame"
    assert padding[0].mean() < 0.7 * frames[7].mean()
    assert np.abs(padding[0] - frames[7] * 0.45).mean() < 12  # the last real frame, dimmed (and a caption)


def test_timeline_advances_in_every_frame(hopper: dict) -> None:
    renderer = SegmentRenderer("Hopper-v5", width=SIZE, height=SIZE, fps=5)
    frames = renderer(hopper["segment"])
    assert renderer.fps == 5.0
    renderer.close()
    bar = (frames[:, -1, :, 2] > 200).sum(axis=1)  # the bar's blue fill
    assert bar[-1] == SIZE and (np.diff(bar) > 0).all()


def test_social_nav_state_round_trip_draws_the_same_scene() -> None:
    env = with_render_state(gym.make("SocialNav-v0", render_mode="rgb_array"))
    env.reset(seed=1)
    states, live = [], []
    for _ in range(6):
        info = env.step(np.array([1.0, 0.2], dtype=np.float32))[-1]
        states.append(info["render_state"])
        live.append(env.render())
    renderer = SegmentRenderer("SocialNav-v0")
    frames = renderer.render_states(np.stack(states), np.ones(6, dtype=bool))
    assert frames.shape == (6, *live[0].shape)
    assert (scene(frames) == scene(np.stack(live))).all()
    assert renderer.fps == 10.0


@pytest.mark.parametrize("env_id", ["MetaWorld-door-close-v3", "MetaWorld-reach-v3", "FetchReach-v4"])
def test_a_clip_shows_its_own_episodes_goal_and_objects(env_id: str) -> None:
    """Meta-World writes each episode's door/goal positions into the model, Fetch draws its target from ``goal``:
    neither is in qpos/qvel. A clip drawn by the separate render env after training moved on shows the segment's
    episode, not the render env's own (before: the door 17,935 of 25,120 pixels off)."""
    if env_id.startswith("Fetch"):
        gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
        gym.register_envs(gymnasium_robotics)
    env = with_render_state(gym.make(env_id, render_mode="rgb_array", width=SIZE, height=SIZE))
    layout = EpisodeLayout.of(env)
    assert layout is not None
    env.reset(seed=1)
    env.action_space.seed(1)
    states, live = [], []
    for _ in range(6):
        states.append(env.step(env.action_space.sample())[-1]["render_state"])
        live.append(env.render())
    episode_a = layout.get()
    env.reset(seed=2)  # training moves on to another episode
    assert not np.allclose(layout.get(), episode_a)
    renderer = SegmentRenderer(env_id, width=SIZE, height=SIZE)
    frames = renderer.render_states(np.stack(states), np.ones(6, dtype=bool))
    assert (scene(frames) == scene(np.stack(live))).all()
    assert np.array_equal(EpisodeLayout.of(renderer.env).get(), episode_a)
    # a state recorded before the layout was (physics only) still draws, in the render env's own layout, as does one
    # that a SegmentBuffer padded with NaN beside newer ones
    physics = len(states[0]) - layout.size
    old = renderer.render_states(np.stack(states)[:, :physics], np.ones(6, dtype=bool))
    padded = np.stack(states).copy()
    padded[:, physics:] = np.nan
    assert (renderer.render_states(padded, np.ones(6, dtype=bool)) == old).all()
    with pytest.raises(ValueError, match=rf"has {len(states[0])} values .* {physics} without it\), got shape \(5,\)"):
        renderer.render_states(np.zeros((1, 5)), np.ones(1, dtype=bool))
    renderer.close()
    env.close()


class Pixels(gym.Env):
    """An env that can draw itself but not restore a state: its frame shows the step count."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(1, self.t, np.float32), 0.0, False, False, {}

    def render(self):
        return np.full((24, 32, 3), 10 * self.t, np.uint8)


def test_envs_without_state_restore_capture_frames() -> None:
    assert isinstance(with_render_state(Pixels(render_mode="rgb_array")), RecordFrames)
    env = RecordFrames(Pixels(render_mode="rgb_array"), capacity=5)  # a small ring, to see old frames expire
    env.reset()
    refs = np.stack([env.step(0)[-1]["render_state"] for _ in range(8)])
    segment = Segments(
        np.zeros((1, 8, 1), np.float32),
        np.zeros((1, 8, 1), np.float32),
        np.zeros((1, 8), np.float32),
        np.ones((1, 8), bool),
        refs[None],
    )
    frames = scene(FrameStoreRenderer()(segment))
    assert [int(f[0, 0, 0]) for f in frames[3:]] == [40, 50, 60, 70, 80]
    # expired frames: the same captioned placeholder (not a uniform frame of the env)
    assert (frames[0] == frames[1]).all() and frames[0].std() > 0
    with pytest.raises(ValueError, match="render_mode"):
        with_render_state(Pixels())


def test_an_env_that_cannot_restore_a_state_is_named_at_every_call() -> None:
    renderer = SegmentRenderer("CartPole-v1")
    for _ in range(2):  # before: the second call raised a bare AssertionError
        with pytest.raises(ValueError, match=r"cannot restore a recorded state .* FrameStoreRenderer"):
            renderer.render_states(np.zeros((3, 4)), np.ones(3, bool))


def test_renderer_refuses_segments_without_states(hopper: dict) -> None:
    seg = hopper["segment"]
    with pytest.raises(ValueError, match="with_render_state"):
        SegmentRenderer("Hopper-v5")(Segments(seg.obs, seg.actions, seg.rewards, seg.mask, None))


def test_headless_backend_choice(monkeypatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "egl")
    assert configure_headless_gl() == "egl"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("os.path.exists", lambda path: False)
    assert configure_headless_gl() == "osmesa"

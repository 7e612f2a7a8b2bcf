"""Turn stored segments into short looping clips that a person can watch.

Two halves, so that rendering costs nothing unless a person looks:

1. **While training**, :func:`with_render_state` wraps each environment so that every step's ``info["render_state"]``
   holds a small vector from which the scene can be drawn again. The :class:`~sb3_sequel.PreferenceRewardWrapper`
   stores it with each segment step (``Segments.states``); nothing is drawn.

   - MuJoCo envs (Hopper, Walker2d, HalfCheetah, Swimmer, Reacher, Meta-World, …): the physics state
     ``[qpos, qvel, mocap_pos, mocap_quat]`` of ``env.unwrapped.data`` (a few dozen floats per step), followed by
     the episode's layout where the env keeps one outside the physics state (:class:`EpisodeLayout`: Meta-World's
     goal and object positions, a Fetch env's goal), so that a clip shows its own episode's goal;
   - envs with ``get_render_state()`` / ``set_render_state(state)`` (SocialNav): whatever that method returns;
   - any other env created with ``render_mode="rgb_array"``: the frame itself is captured into an in-memory
     :class:`FrameStore` ring, and the step stores only ``[store id, frame number]``. Such clips can only be drawn
     by the process that trained (and only while the frame is still in the ring); the human teacher's clip worker
     draws every clip of a session as soon as the session starts, so they are on disk before the frames expire.

   ``render_state`` at step t is the state *after* action a_t, so a clip shows what each action led to (including
   the fall that ended an episode).

2. **When a segment is shown**, :class:`SegmentRenderer` builds a separate env with ``render_mode="rgb_array"``,
   puts each recorded state back (``mujoco.mj_forward`` after writing qpos/qvel, or ``set_render_state``) and
   renders it offscreen. Absorbing padding steps (``mask`` False: the episode had ended) repeat the last real frame,
   dimmed and marked "episode ended", so both clips of a query keep the same number of frames and stay in step. A
   thin bar along the bottom of every frame shows how far into the segment the clip is.

Clips are **animated WebP** files written with Pillow (:func:`write_clip`): an ``<img>`` tag in every current
browser plays and loops them, no video codec or ffmpeg is needed, and a 50-frame 160×160 Hopper clip is about 120 kB.
(Pillow builds without WebP support fall back to GIF.)

Headless OpenGL: MuJoCo's offscreen backend comes from ``MUJOCO_GL``. :func:`configure_headless_gl` keeps a value the
user set, else picks ``egl`` when an NVIDIA GPU is visible, leaves the default (GLFW) when a display exists, and
``osmesa`` (software, ``apt-get install libosmesa6``) otherwise.
"""

from __future__ import annotations

import io
import itertools
import os
import threading
import weakref
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_sequel.segments import Segments
from sb3_sequel.utils import atomic_write_bytes

#: Clips play at the env's ``render_fps`` but never faster than this: MuJoCo envs run at 60-125 fps, too fast to judge.
MAX_FPS = 25
#: Brightness of the frozen last frame shown on absorbing (post-termination) steps.
ENDED_DIM = 0.45
#: Height in pixels of the progress bar drawn along the bottom of every frame, and its colours.
TIMELINE_ROWS = 3
TIMELINE_BACK = np.array([40, 40, 40], dtype=np.uint8)
TIMELINE_FORE = np.array([80, 170, 255], dtype=np.uint8)
#: A renderer: one segment (a :class:`Segments` of length 1) → (L, H, W, 3) uint8 frames, one per step.
RenderFn = Callable[[Segments], np.ndarray]


def configure_headless_gl() -> str:
    """Choose MuJoCo's OpenGL backend for offscreen rendering (``MUJOCO_GL``) unless the user already did.

    :return: the backend in force (``""`` means MuJoCo's default, GLFW)
    """
    current = os.environ.get("MUJOCO_GL")
    if current is not None:
        return current
    if os.path.exists("/dev/nvidia0") or os.path.exists("/dev/nvidiactl"):
        backend = "egl"
    elif os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return ""
    else:
        backend = "osmesa"
    os.environ["MUJOCO_GL"] = backend
    from sb3_sequel.headless import preload_triton

    preload_triton()  # before MuJoCo loads Mesa (sb3_sequel.headless)
    return backend


# ------------------------------------------------------------------------------------------------ recording
def _mujoco_parts(env: gym.Env) -> tuple[Any, Any] | None:
    """(model, data) of a MuJoCo env, or None."""
    unwrapped = env.unwrapped
    model, data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)
    if model is None or data is None or not hasattr(data, "qpos") or not hasattr(model, "nq"):
        return None
    return model, data


def mujoco_state(model: Any, data: Any) -> np.ndarray:
    """The physics state needed to draw a MuJoCo scene: ``[qpos, qvel, mocap_pos, mocap_quat]`` (float64)."""
    return np.concatenate([data.qpos, data.qvel, data.mocap_pos.ravel(), data.mocap_quat.ravel()])


def mujoco_state_size(model: Any) -> int:
    """Values in a :func:`mujoco_state` vector of ``model``: nq + nv + 7 per mocap body."""
    return int(model.nq + model.nv + 7 * model.nmocap)


def set_mujoco_state(model: Any, data: Any, state: np.ndarray) -> None:
    """Write a vector from :func:`mujoco_state` back into ``data`` and recompute positions (``mj_forward``)."""
    import mujoco

    nq, nv, nm = model.nq, model.nv, model.nmocap
    expected = mujoco_state_size(model)
    if state.shape != (expected,):
        raise ValueError(
            f"a MuJoCo render state for this model has {expected} values (nq={nq}, nv={nv}, nmocap={nm}), got shape "
            f"{state.shape}; was the segment recorded in a different environment?"
        )
    data.qpos[:] = state[:nq]
    data.qvel[:] = state[nq : nq + nv]
    if nm:
        data.mocap_pos[:] = state[nq + nv : nq + nv + 3 * nm].reshape(nm, 3)
        data.mocap_quat[:] = state[nq + nv + 3 * nm :].reshape(nm, 4)
    mujoco.mj_forward(model, data)


class EpisodeLayout:
    """What a MuJoCo env draws that the physics state does not hold: the per-episode layout it writes into the model.

    - Meta-World: each episode's goal and object positions come from the task vector ``_last_rand_vec`` and are
      written into ``model.site_pos`` / ``model.body_pos`` at reset (a door, a drawer, the goal marker). Restoring
      sets the vector, frozen, and resets the env once (only when the vector changes).
    - Goal envs of Gymnasium-Robotics (Fetch): ``goal``, from which ``_render_callback`` places the target marker.

    Recorded after the physics state (:class:`RecordRenderState`); a state recorded without it (before this existed)
    still renders, in the render env's own layout.
    """

    def __init__(self, unwrapped: Any, kind: str) -> None:
        self.unwrapped = unwrapped
        self.kind = kind

    @classmethod
    def of(cls, env: gym.Env) -> EpisodeLayout | None:
        """The layout of ``env`` (None for envs whose scene the physics state describes, e.g. Hopper, Reacher)."""
        unwrapped = env.unwrapped
        if hasattr(unwrapped, "_last_rand_vec") and hasattr(unwrapped, "_freeze_rand_vec"):
            return cls(unwrapped, "task_vector")
        if callable(getattr(unwrapped, "_render_callback", None)) and isinstance(getattr(unwrapped, "goal", None), np.ndarray):
            return cls(unwrapped, "goal")
        return None

    def get(self) -> np.ndarray:
        value = self.unwrapped._last_rand_vec if self.kind == "task_vector" else self.unwrapped.goal
        return np.asarray(value, dtype=np.float64).ravel()

    @property
    def size(self) -> int:
        """Values :meth:`get` returns (read after a reset)."""
        space = getattr(self.unwrapped, "_random_reset_space", None) if self.kind == "task_vector" else None
        return int(space.low.size) if space is not None else int(self.get().size)

    def set(self, values: np.ndarray) -> None:
        u = self.unwrapped
        if self.kind == "goal":
            u.goal = np.asarray(values, dtype=np.float64).reshape(np.shape(u.goal)).copy()
            return
        if u._last_rand_vec is not None and np.array_equal(np.asarray(u._last_rand_vec, dtype=np.float64), values):
            return
        frozen = u._freeze_rand_vec
        u._freeze_rand_vec, u._last_rand_vec = True, np.asarray(values, dtype=np.float64).copy()
        try:
            u.reset()  # reset_model places the goal and objects from the frozen vector
        finally:
            u._freeze_rand_vec = frozen


class RecordRenderState(gym.Wrapper):
    """Puts ``info["render_state"]`` (the state after the step, float64 vector) into every step's info.

    Uses ``env.unwrapped.get_render_state()`` when the env has one, else the MuJoCo physics state. Costs one small
    copy per step; nothing is drawn.

    :param env: a MuJoCo env or an env with ``get_render_state()``
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        getter = getattr(env.unwrapped, "get_render_state", None)
        parts = _mujoco_parts(env)
        if callable(getter):
            self._get: Callable[[], np.ndarray] = lambda: np.asarray(getter(), dtype=np.float64)
        elif parts is not None:
            model, data = parts
            layout = EpisodeLayout.of(env)
            if layout is None:
                self._get = lambda: mujoco_state(model, data)
            else:
                self._get = lambda: np.concatenate([mujoco_state(model, data), layout.get()])
        else:
            raise ValueError(
                f"RecordRenderState needs a MuJoCo env or one with get_render_state(), got {env.unwrapped!r}; "
                "use with_render_state(env), which captures rgb_array frames for other envs"
            )

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["render_state"] = self._get()
        return obs, reward, terminated, truncated, info


def _mujoco_restore(env: gym.Env, model: Any, data: Any) -> Callable[[np.ndarray], None]:
    """A function that puts a recorded MuJoCo render state (physics state, then the :class:`EpisodeLayout` where the
    env has one) back into ``env``."""
    layout = EpisodeLayout.of(env)
    if layout is None:
        return lambda state: set_mujoco_state(model, data, state)
    physics, extra = mujoco_state_size(model), layout.size

    def restore(state: np.ndarray) -> None:
        if state.shape == (physics + extra,):
            if not np.isnan(state[physics:]).all():  # NaN: recorded without it (SegmentBuffer pads so)
                layout.set(state[physics:])
            state = state[:physics]
        elif state.shape != (physics,):
            raise ValueError(
                f"a MuJoCo render state for this model has {physics + extra} values (nq={model.nq}, nv={model.nv}, "
                f"nmocap={model.nmocap}, {extra} of the episode's layout; {physics} without it), got shape "
                f"{state.shape}; was the segment recorded in a different environment?"
            )
        set_mujoco_state(model, data, state)

    return restore


class FrameStore:
    """A ring of the most recent frames of one env, addressed by frame number (for envs without state restore).

    :param capacity: frames kept; older ones are overwritten (their clips then show "frame no longer available")
    """

    _ids = itertools.count(1)
    _stores: weakref.WeakValueDictionary[int, FrameStore] = weakref.WeakValueDictionary()

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 frame, got {capacity}")
        self.capacity = capacity
        self.store_id = next(self._ids)
        self.frames: np.ndarray | None = None
        self.count = 0
        self._lock = threading.Lock()
        FrameStore._stores[self.store_id] = self

    @classmethod
    def get(cls, store_id: int) -> FrameStore | None:
        return cls._stores.get(store_id)

    def add(self, frame: np.ndarray) -> int:
        """Store a frame; returns its frame number."""
        with self._lock:
            if self.frames is None:
                self.frames = np.zeros((self.capacity, *frame.shape), dtype=np.uint8)
            number = self.count
            self.frames[number % self.capacity] = frame
            self.count += 1
            return number

    def lookup(self, number: int) -> np.ndarray | None:
        with self._lock:
            if self.frames is None or not (self.count - self.capacity <= number < self.count) or number < 0:
                return None
            return self.frames[number % self.capacity].copy()


class RecordFrames(gym.Wrapper):
    """Captures ``env.render()`` after every step into a :class:`FrameStore`; ``info["render_state"]`` = [store, frame].

    For envs whose state cannot be restored. Rendering every step is slow; prefer state recording where possible.
    The frames live in this process only (use a ``DummyVecEnv``).

    :param env: an env created with ``render_mode="rgb_array"``
    :param capacity: frames kept in the ring (about 50 kB each at 128×128)
    """

    def __init__(self, env: gym.Env, capacity: int = 20_000) -> None:
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(f"RecordFrames needs an env created with render_mode='rgb_array', got {env.render_mode!r}")
        self.store = FrameStore(capacity)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        number = self.store.add(np.asarray(self.env.render(), dtype=np.uint8))
        info["render_state"] = np.array([self.store.store_id, number], dtype=np.float64)
        return obs, reward, terminated, truncated, info


def can_restore_state(env: gym.Env) -> bool:
    """Whether a segment of ``env`` can be re-rendered afterwards from recorded states."""
    return callable(getattr(env.unwrapped, "set_render_state", None)) or _mujoco_parts(env) is not None


def with_render_state(env: gym.Env) -> gym.Env:
    """Wrap ``env`` so that every step reports ``info["render_state"]`` (see the module docstring for what it holds).

    MuJoCo envs and envs with ``get_render_state()`` get :class:`RecordRenderState`; other envs created with
    ``render_mode="rgb_array"`` get :class:`RecordFrames`; anything else raises ValueError.
    """
    if callable(getattr(env.unwrapped, "get_render_state", None)) or _mujoco_parts(env) is not None:
        return RecordRenderState(env)
    if env.render_mode == "rgb_array":
        return RecordFrames(env)
    raise ValueError(
        f"{env.unwrapped!r} can neither restore its state (not MuJoCo, no get_render_state()) nor render frames "
        "(render_mode is not 'rgb_array'); create it with gym.make(env_id, render_mode='rgb_array')"
    )


# ------------------------------------------------------------------------------------------------ rendering
def ended_frame(last: np.ndarray | None, shape: tuple[int, ...], text: str = "episode ended") -> np.ndarray:
    """The frame shown on absorbing steps: the last real frame, dimmed, with ``text`` written across it."""
    from PIL import Image, ImageDraw

    base = np.full(shape, 96, dtype=np.uint8) if last is None else (last.astype(np.float32) * ENDED_DIM).astype(np.uint8)
    image = Image.fromarray(base)
    draw = ImageDraw.Draw(image)
    x0, y0, x1, y1 = draw.textbbox((0, 0), text)
    w, h = image.size
    if x1 - x0 > w - 4:  # too narrow for the sentence: its last word still says it
        text = text.split()[-1]
        x0, y0, x1, y1 = draw.textbbox((0, 0), text)
    draw.text(((w - (x1 - x0)) // 2, (h - (y1 - y0)) // 2), text, fill=(255, 255, 255))
    return np.asarray(image)


def _frames_with_padding(draw: Callable[[int], np.ndarray | None], mask: np.ndarray) -> np.ndarray:
    """Frames for every step: ``draw(t)`` on real steps, the "episode ended" frame on padding."""
    frames: list[np.ndarray | None] = []
    last: np.ndarray | None = None
    for t, real in enumerate(mask):
        frame = draw(t) if real else None
        if frame is not None:
            last = frame
        frames.append(frame)
    if last is None:
        raise ValueError("the segment has no real step to draw (its mask is all False)")
    ended: np.ndarray | None = None
    out = []
    for t, frame in enumerate(frames):
        if frame is None:
            if not mask[t]:
                ended = ended_frame(last, last.shape) if ended is None else ended
                frame = ended
            else:
                frame = ended_frame(None, last.shape, "frame no longer available")
        out.append(frame)
    return add_timeline(np.stack(out))


def add_timeline(frames: np.ndarray, rows: int = TIMELINE_ROWS) -> np.ndarray:
    """Draw a progress bar along the bottom of each frame: where in the segment the clip is.

    Both clips of a query show the same bar, which also makes consecutive frames differ (WebP/GIF encoders merge
    identical consecutive frames) whenever the frame is at least as wide as the segment is long.
    """
    frames = frames.copy()
    n, _, width = frames.shape[:3]
    frames[:, -rows:] = TIMELINE_BACK
    for t in range(n):
        frames[t, -rows:, : max(int(round(width * (t + 1) / n)), 1)] = TIMELINE_FORE
    return frames


class SegmentRenderer:
    """Re-renders segments offscreen from their recorded render states (MuJoCo or ``set_render_state`` envs).

    The render env is built on first use and reused; call :meth:`close` to free it. Not thread-safe: an OpenGL
    context belongs to one thread, so use one renderer per thread (the web app keeps one worker thread).

    :param env_id: the gymnasium id the segments were recorded in
    :param env_kwargs: keyword arguments the training env was made with (e.g. Meta-World's ``env_name``)
    :param width: frame width in pixels (MuJoCo envs; envs that draw at a fixed size keep theirs)
    :param height: frame height in pixels
    :param fps: clip frame rate; None: the env's ``render_fps``, at most :data:`MAX_FPS`
    :param make_env: build the render env yourself instead of ``gym.make(env_id, render_mode="rgb_array", …)``
    """

    def __init__(
        self,
        env_id: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        width: int = 160,
        height: int = 160,
        fps: float | None = None,
        make_env: Callable[[], gym.Env] | None = None,
    ) -> None:
        if env_id is None and make_env is None:
            raise ValueError("SegmentRenderer needs an env_id or a make_env function, got neither")
        if width < 16 or height < 16:
            raise ValueError(f"width and height must be at least 16 pixels, got {width}x{height}")
        if fps is not None and not 0 < fps <= 120:
            raise ValueError(f"fps must be in (0, 120], got {fps}")
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.width = int(width)
        self.height = int(height)
        self._fps = fps
        self._make_env = make_env
        self._env: gym.Env | None = None
        self._restore: Callable[[np.ndarray], None] | None = None

    @property
    def env(self) -> gym.Env:
        if self._env is None:
            configure_headless_gl()
            self._env = self._build_env()
            self._env.reset(seed=0)
            unwrapped = self._env.unwrapped
            setter = getattr(unwrapped, "set_render_state", None)
            parts = _mujoco_parts(self._env)
            if callable(setter):
                self._restore = setter
            elif parts is not None:
                self._restore = _mujoco_restore(self._env, *parts)
            else:
                self._env.close()
                self._env = None  # the next call says the same, not a bare AssertionError
                raise ValueError(
                    f"{self.env_id or unwrapped!r} cannot restore a recorded state (not MuJoCo, no set_render_state()); "
                    "record such envs with RecordFrames and render with FrameStoreRenderer"
                )
        return self._env

    def _build_env(self) -> gym.Env:
        if self._make_env is not None:
            env = self._make_env()
            if env.render_mode != "rgb_array":
                raise ValueError(f"make_env must build an env with render_mode='rgb_array', got {env.render_mode!r}")
            return env
        assert self.env_id is not None
        try:
            return gym.make(self.env_id, render_mode="rgb_array", width=self.width, height=self.height, **self.env_kwargs)
        except TypeError:  # envs that draw at a fixed size take no width/height
            return gym.make(self.env_id, render_mode="rgb_array", **self.env_kwargs)

    @property
    def fps(self) -> float:
        if self._fps is not None:
            return float(self._fps)
        native = self.env.metadata.get("render_fps") or MAX_FPS
        return float(min(native, MAX_FPS))

    def render_states(self, states: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(L, H, W, 3) uint8 frames for one segment's render states (L, S) and mask (L,)."""
        env = self.env
        assert self._restore is not None
        states = np.asarray(states, dtype=np.float64)
        mask = np.asarray(mask, dtype=bool)

        def draw(t: int) -> np.ndarray:
            self._restore(states[t])  # type: ignore[misc]
            return np.asarray(env.render(), dtype=np.uint8).copy()

        return _frames_with_padding(draw, mask)

    def __call__(self, segment: Segments) -> np.ndarray:
        if segment.states is None:
            raise ValueError(
                "the segment carries no render states; record them by wrapping the training env with "
                "sb3_sequel.render.with_render_state(env)"
            )
        return self.render_states(segment.states[0], segment.mask[0])

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
            self._restore = None

    def __getstate__(self) -> dict[str, Any]:
        # The render env (and its OpenGL context) is rebuilt on first use after unpickling.
        state = self.__dict__.copy()
        state.update(_env=None, _restore=None)
        return state


class FrameStoreRenderer:
    """Renders segments recorded by :class:`RecordFrames` by looking their frames up in this process's stores.

    :param fps: clip frame rate
    """

    def __init__(self, fps: float = 10.0) -> None:
        self.fps = float(fps)

    def __call__(self, segment: Segments) -> np.ndarray:
        if segment.states is None or segment.states.shape[-1] != 2:
            raise ValueError("FrameStoreRenderer needs segments recorded with RecordFrames (render_state = [store, frame])")
        refs, mask = segment.states[0], segment.mask[0]

        def draw(t: int) -> np.ndarray | None:
            store = FrameStore.get(int(refs[t, 0]))
            return None if store is None else store.lookup(int(refs[t, 1]))

        return _frames_with_padding(draw, mask)


# ------------------------------------------------------------------------------------------------ clip files
def encode_clip(frames: np.ndarray, fps: float) -> tuple[bytes, str]:
    """Encode (T, H, W, 3) uint8 frames as a looping animation; returns the bytes and the file suffix."""
    from PIL import Image, features

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty (T, H, W, 3) uint8 array, got {frames.dtype} {frames.shape}")
    images = [Image.fromarray(f) for f in frames]
    duration = max(int(round(1000.0 / fps)), 10)
    buf = io.BytesIO()
    if features.check("webp"):
        images[0].save(
            buf, format="WEBP", save_all=True, append_images=images[1:], duration=duration, loop=0, quality=80, method=2
        )
        return buf.getvalue(), ".webp"
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)
    return buf.getvalue(), ".gif"


def clip_suffix() -> str:
    """The file suffix :func:`encode_clip` produces with this Pillow build."""
    from PIL import features

    return ".webp" if features.check("webp") else ".gif"


def write_clip(frames: np.ndarray, path: str | os.PathLike, fps: float) -> str:
    """Write a looping clip atomically (a crash leaves no torn file); returns the path written."""
    data, _ = encode_clip(frames, fps)
    atomic_write_bytes(path, data)
    return os.fspath(path)


def read_clip(path: str | os.PathLike) -> np.ndarray:
    """Decode a clip back into (T, H, W, 3) uint8 frames (for tests and inspection)."""
    from PIL import Image, ImageSequence

    with Image.open(path) as image:
        return np.stack([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(image)])


def render_segment_clip(render: RenderFn, segment: Segments, path: str | os.PathLike, fps: float | None = None) -> str:
    """Draw one segment (length-1 :class:`Segments`) with ``render`` and write it as a clip at ``path``."""
    if len(segment) != 1:
        raise ValueError(f"render_segment_clip draws one segment, got {len(segment)}")
    rate = fps if fps is not None else float(getattr(render, "fps", 10.0))
    return write_clip(render(segment), path, rate)

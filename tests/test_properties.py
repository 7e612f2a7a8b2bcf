"""Property: every public constructor answers any argument value with success or a ValueError/TypeError that says why,
and a success holds what it was given: a flag was a bool, an attribute named after an argument has the argument's value.

Random values (ints, floats with NaN/inf/negatives, strings, None, booleans, lists, dicts) replace one argument, or any
subset of them; the others keep their defaults (or a valid value), so that validation deep in a constructor is reached.
Numbers stay small (integers below 65, floats within ±100) or lie beyond int64: middle-sized sizes would only test
whether this machine can allocate a huge buffer, and a cap on the address space turns such an accident into a test
failure instead of an out-of-memory kill on a shared machine. A list of notorious values is also tried on every argument.
Where an argument is a path, a path that does not exist raises FileNotFoundError, as ``open`` does.
"""

import contextlib
import inspect
import resource

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, RecordedTeacher, RewardModel
from sb3_sequel.augment.temporal_crop import TemporalCrop
from sb3_sequel.envs.social_nav import SocialNavEnv
from sb3_sequel.segments import SegmentBuffer, Segments
from sb3_sequel.teachers import ScriptedTeacher
from sb3_sequel.vae import SegmentVAE

# derandomize: the same examples on every run (tests are deterministic); database=None: nothing written to disk
ONE_ARGUMENT = settings(
    max_examples=25, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)
ALL_ARGUMENTS = settings(ONE_ARGUMENT, max_examples=60)

INTS = st.integers(-10, 64) | st.sampled_from([2**63, -(2**63), 2**64, 10**30])
FLOATS = st.floats(-100, 100) | st.sampled_from([float("nan"), float("inf"), float("-inf"), -0.0, 5e-324, 1e19, 1e300, -1e300])
WILD = st.one_of(
    st.none(),
    st.booleans(),
    INTS,
    FLOATS,
    st.text(max_size=12),
    st.lists(INTS | FLOATS | st.text(max_size=3), max_size=4),
    st.dictionaries(st.text(max_size=6), INTS | st.text(max_size=3), max_size=2),
)


@contextlib.contextmanager
def memory_cap(headroom=2 * 2**30):
    """Limit the address space to what the process uses now plus ``headroom`` bytes (Linux; elsewhere no limit)."""
    try:
        with open("/proc/self/status") as f:
            used = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    except (OSError, StopIteration):
        yield
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = used + headroom if hard == resource.RLIM_INFINITY else min(used + headroom, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


#: (class, argument) whose attribute documentedly holds something else than the argument: not compared
TRANSFORMED = {
    (PreferenceCallback, "crop_window"),  # 0 unless temporal cropping is on
    (PreferenceCallback, "save_path"),  # resolved when training starts (the argument is kept as save_path_arg)
    (PreferenceRewardWrapper, "venv"),  # a gymnasium env or an id is made and put in a DummyVecEnv
    (RecordedTeacher, "dataset"),  # a path is loaded
}
#: documented spellings: ScriptedTeacher(beta=-1) is the perfectly rational teacher, beta = inf
SYNONYMS = {(ScriptedTeacher, "beta", -1): float("inf")}
#: flags annotated ``bool`` that accept any value and keep bool(value) (or the value itself): "false", nan and -1
#: switch them on. A real bug of the package; the one-argument cases of these flags are expected to fail until fixed.


def _plain(value):
    """A number, string or list of them: what an attribute can be compared with."""
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    return isinstance(value, (bool, int, float, str, np.number))


def _same(got, given):
    """``got`` holds ``given``: equal strings, numerically equal numbers (NaN equals NaN), sequences element-wise."""
    if isinstance(given, (list, tuple)):
        return isinstance(got, (list, tuple)) and len(got) == len(given) and all(map(_same, got, given))
    if isinstance(given, str) or isinstance(got, str):
        return got == given
    try:
        a, b = float(got), float(given)
    except (TypeError, ValueError, OverflowError):
        return False
    return a == b or (a != a and b != b)


def holds_what_it_was_given(factory, obj, kwargs):
    """After a successful construction: a ``bool`` argument was a bool, and an attribute named after an argument
    holds that argument's value (None asks for the default and is not compared)."""
    parameters = inspect.signature(factory).parameters
    for name, value in kwargs.items():
        if value is None:
            continue
        if str(parameters[name].annotation) in ("bool", "bool | None", "<class 'bool'>"):
            assert isinstance(value, (bool, np.bool_)), f"{factory.__name__}({name}={value!r}) was accepted for a flag"
        if (factory, name) in TRANSFORMED or not _plain(value) or not hasattr(obj, name):
            continue
        expected = value if isinstance(value, list) else SYNONYMS.get((factory, name, value), value)
        got = getattr(obj, name)
        assert _same(got, expected), f"{factory.__name__}({name}={value!r}) holds {name}={got!r}"


def answers_clearly(factory, kwargs, also=()):
    """Build ``factory(**kwargs)``; only ValueError/TypeError (and ``also``) with a message may come out, and a
    constructor that succeeds must hold the values it was given (:func:`holds_what_it_was_given`)."""
    try:
        with memory_cap():
            obj = factory(**kwargs)
    except (ValueError, TypeError, *also) as exc:
        assert str(exc).strip(), f"{type(exc).__name__} without a message for {kwargs!r}"
        return None
    try:
        holds_what_it_was_given(factory, obj, kwargs)
    finally:
        close = getattr(obj, "close", None)
        if callable(close):
            close()
    return obj


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("properties")
    rng = np.random.default_rng(0)
    ds = PreferenceDataset(6, 3, 1)
    s = Segments(
        rng.normal(size=(4, 6, 3)).astype(np.float32),
        np.zeros((4, 6, 1), np.float32),
        np.zeros((4, 6), np.float32),
        np.ones((4, 6), bool),
    )
    ds.add(s[np.arange(2)], s[np.arange(2, 4)], [0.0, 1.0])
    ds.save(folder / "prefs")
    (folder / "bad.json").write_text("{")
    (folder / "bad.npz").write_bytes(b"")
    RewardModel(3, 1, hidden_sizes=(8,)).save(folder / "rm.pt")
    (folder / "bad.pt").write_bytes(b"garbage")
    return {
        "dataset": ds,
        "prefs": str(folder / "prefs"),
        "bad_prefs": str(folder / "bad"),
        "rm": str(folder / "rm.pt"),
        "bad_rm": str(folder / "bad.pt"),
    }


def _venvs(files):
    return st.one_of(
        st.builds(lambda: gym.make("Pendulum-v1")),
        st.builds(lambda: DummyVecEnv([lambda: gym.make("Pendulum-v1")])),
        st.builds(SocialNavEnv),
        st.sampled_from(["Pendulum-v1", "CartPole-v1", "NoSuchEnv-v0", "sb3_sequel:Nothing-v1", "nomodule:Env-v0", "bad id"]),
    )


def _pendulum():
    return gym.make("Pendulum-v1")


#: constructor → (strategies of its required arguments given the test files, a valid value of each, other allowed errors);
#: the optional arguments are read from the signature, so a new argument is tested without touching this table
CONSTRUCTORS = {
    PreferenceCallback: (lambda files: {}, lambda files: {}, ()),
    ScriptedTeacher: (lambda files: {}, lambda files: {}, ()),
    RewardModel: (
        lambda files: {"obs_dim": st.integers(1, 8), "act_dim": st.integers(0, 4)},
        lambda files: {"obs_dim": 3, "act_dim": 1},
        (),
    ),
    SegmentBuffer: (
        lambda files: {
            "capacity": st.integers(2, 50),
            "length": st.integers(1, 50),
            "obs_dim": st.integers(1, 8),
            "act_dim": st.integers(0, 4),
        },
        lambda files: {"capacity": 4, "length": 5, "obs_dim": 3, "act_dim": 1},
        (),
    ),
    TemporalCrop: (
        lambda files: {
            "segment_length": st.integers(2, 60),
            "crop_window": st.integers(1, 10),
            "generator": st.builds(torch.Generator),
        },
        lambda files: {"segment_length": 10, "crop_window": 2, "generator": torch.Generator()},
        (),
    ),
    SegmentVAE: (
        lambda files: {"feature_dim": st.integers(1, 8), "segment_length": st.integers(4, 20)},
        lambda files: {"feature_dim": 3, "segment_length": 8},
        (),
    ),
    PreferenceDataset: (
        lambda files: {"length": st.integers(1, 20), "obs_dim": st.integers(1, 8), "act_dim": st.integers(0, 4)},
        lambda files: {"length": 5, "obs_dim": 3, "act_dim": 1},
        (),
    ),
    RecordedTeacher: (
        lambda files: {
            "dataset": st.sampled_from([files["dataset"], files["prefs"], files["prefs"] + ".npz", files["bad_prefs"]])
        },
        lambda files: {"dataset": files["dataset"]},
        (FileNotFoundError,),
    ),
    SocialNavEnv: (lambda files: {}, lambda files: {}, ()),
    PreferenceRewardWrapper: (
        lambda files: {
            "venv": st.one_of(
                st.builds(_pendulum),
                st.builds(lambda: DummyVecEnv([_pendulum])),
                st.builds(SocialNavEnv),
                st.sampled_from(
                    ["Pendulum-v1", "CartPole-v1", "NoSuchEnv-v0", "sb3_sequel:Nothing-v1", "nomodule:Env-v0", "bad id"]
                ),
            )
        },
        lambda files: {"venv": _pendulum()},
        (FileNotFoundError,),
    ),
}
#: values that broke constructors before, tried on every argument of every constructor
NOTORIOUS = [
    None,
    True,
    False,
    0,
    -1,
    2**63,
    10**30,
    0.5,
    -0.0,
    float("nan"),
    float("inf"),
    float("-inf"),
    1e300,
    "",
    "abc",
    [],
    [0],
    [-1],
    [float("nan")],
    [float("inf")],
    [1e300],
    [0.5],
    {},
    {"a": 1},
    object(),
    np.int64(3),
    np.float32(0.5),
    torch.tensor(1.0),
]


def optional_arguments(cls):
    return [p.name for p in inspect.signature(cls).parameters.values() if p.default is not inspect.Parameter.empty]


def required_arguments(cls):
    return [p.name for p in inspect.signature(cls).parameters.values() if p.default is inspect.Parameter.empty]


CASES = [
    pytest.param(cls, arg, id=f"{cls.__name__}-{arg}")
    for cls in CONSTRUCTORS
    for arg in [*optional_arguments(cls), *required_arguments(cls)]
]


def test_the_table_knows_every_required_argument(files):
    for cls, (required, valid, _) in CONSTRUCTORS.items():
        assert sorted(required(files)) == sorted(valid(files)) == sorted(required_arguments(cls)), cls.__name__


@pytest.mark.parametrize("cls", list(CONSTRUCTORS), ids=lambda cls: cls.__name__)
def test_notorious_values(cls, files):
    """Every argument, one at a time, gets each of the values that are known to slip through validation."""
    _, valid, also = CONSTRUCTORS[cls]
    for arg in [*optional_arguments(cls), *required_arguments(cls)]:
        for value in NOTORIOUS:
            answers_clearly(cls, {**valid(files), arg: value}, also)


@pytest.mark.parametrize("cls,arg", CASES)
@ONE_ARGUMENT
@given(data=st.data())
def test_one_wild_argument(cls, arg, data, files):
    """One argument is wild, the required others valid, the optional others at their defaults."""
    required, _, also = CONSTRUCTORS[cls]
    kwargs = {name: data.draw(strategy, label=name) for name, strategy in required(files).items() if name != arg}
    kwargs[arg] = data.draw(WILD, label=arg)
    answers_clearly(cls, kwargs, also)


@pytest.mark.parametrize("cls", list(CONSTRUCTORS), ids=lambda cls: cls.__name__)
@ALL_ARGUMENTS
@given(data=st.data())
def test_any_wild_arguments(cls, data, files):
    """Any subset of the arguments is wild at once; the required others are valid."""
    required, _, also = CONSTRUCTORS[cls]
    strategies = {name: strategy | WILD for name, strategy in required(files).items()}
    kwargs = data.draw(st.fixed_dictionaries(strategies, optional=dict.fromkeys(optional_arguments(cls), WILD)))
    answers_clearly(cls, kwargs, also)

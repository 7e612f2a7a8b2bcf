"""The preference dataset: its on-disk format (v1), merge / split / export, and what happens to bad files."""

import csv
import io
import json
import os
import re
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import sb3_sequel.dataset as dataset_module
from sb3_sequel.dataset import FORMAT_NAME, PreferenceDataset
from sb3_sequel.segments import Segments

DATA_DIR = Path(__file__).parent / "data"
FIXTURE = DATA_DIR / "preferences_v1"
SPACES = {
    "observation_space": "Box(-1.0, 1.0, (3,), float32)",
    "action_space": "Box(-2.0, 2.0, (2,), float32)",
    "obs_dim": 3,
    "act_dim": 2,
}


def make_segments(rng, n, length=5, obs_dim=3, act_dim=2, states=False):
    obs = rng.normal(size=(n, length, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, length, act_dim)).astype(np.float32)
    rewards = obs[..., 0].copy()
    mask = np.ones((n, length), bool)
    return Segments(obs, actions, rewards, mask, rng.normal(size=(n, length, 4)) if states else None)


def make_dataset(
    n=10, seed=0, teacher="scripted:oracle", length=5, obs_dim=3, act_dim=2, states=False, crop_window=0, spaces=SPACES
):
    rng = np.random.default_rng(seed)
    ds = PreferenceDataset(length, obs_dim, act_dim, spaces, crop_window=crop_window)
    s0 = make_segments(rng, n, length, obs_dim, act_dim, states)
    s1 = make_segments(rng, n, length, obs_dim, act_dim, states)
    labels = rng.choice([0.0, 0.5, 1.0], size=n).astype(np.float32)
    ds.add(s0, s1, labels, teacher=teacher, timestep=100 * seed, session=seed, times=1.7e9 + np.arange(n))
    return ds


def assert_same(a: PreferenceDataset, b: PreferenceDataset) -> None:
    assert (a.length, a.obs_dim, a.act_dim, a.crop_window, a.teachers, a.spaces) == (
        b.length,
        b.obs_dim,
        b.act_dim,
        b.crop_window,
        b.teachers,
        b.spaces,
    )
    xa, xb = a.arrays(), b.arrays()
    assert sorted(xa) == sorted(xb)
    for key in xa:
        assert xa[key].dtype == xb[key].dtype, key
        np.testing.assert_array_equal(xa[key], xb[key], err_msg=key)


# ------------------------------------------------------------------------------------------ the committed v1 fixture
def fixture_dataset() -> PreferenceDataset:
    """The content of ``tests/data/preferences_v1``: every value is a short binary fraction, exact in float32."""
    n, length = 4, 5
    i, t, k = np.meshgrid(np.arange(n), np.arange(length), np.arange(3), indexing="ij")
    obs = (i + t / 8 + k / 64).astype(np.float32)
    actions = (obs[..., :2] / 2).astype(np.float32)
    mask = np.ones((n, length), bool)
    mask[3, 3:] = False  # query 3's σ0 terminated after 3 steps: absorbing padding
    obs[~mask], actions[~mask] = 0.0, 0.0
    rewards = np.where(mask, obs[..., 0], 0.0).astype(np.float32)
    states = np.arange(n * length * 2, dtype=np.float64).reshape(n, length, 2) / 4
    seg0 = Segments(obs, actions, rewards, mask, states)
    seg1 = Segments(
        -obs[::-1].copy(), -actions[::-1].copy(), -rewards[::-1].copy(), np.ones((n, length), bool), -states.copy()
    )
    ds = PreferenceDataset(length, 3, 2, SPACES)
    ds.add(
        seg0[np.array([0, 1])],
        seg1[np.array([0, 1])],
        [0.0, 1.0],
        teacher="human",
        timestep=1000,
        session=0,
        times=[1700000000.5, 1700000001.25],
    )
    ds.add(
        seg0[np.array([2, 3])],
        seg1[np.array([2, 3])],
        [0.5, 1.0],
        teacher="scripted:oracle",
        timestep=2000,
        session=1,
        times=[1700000100.0, 1700000101.0],
    )
    return ds


def write_v1_fixture(base: Path) -> None:
    """Write the fixture once (``python tests/test_dataset.py``), with the JSON keys of the first v1 writer only."""
    ds = fixture_dataset()
    ds.save(base, overwrite=True)
    meta = json.loads(base.with_suffix(".json").read_text())
    for key in ("crop_window", "created_by"):  # optional keys added later within v1
        meta.pop(key)
    base.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def test_the_committed_v1_fixture_loads_forever():
    ds = PreferenceDataset.load(FIXTURE)
    assert len(ds) == 4 and ds.length == 5 and (ds.obs_dim, ds.act_dim) == (3, 2)
    assert ds.crop_window == 0  # absent from the first v1 files: the whole segment was judged
    assert ds.teachers == ["human", "scripted:oracle"]
    assert ds.query_teachers() == ["human", "human", "scripted:oracle", "scripted:oracle"]
    np.testing.assert_array_equal(ds.labels, [0.0, 1.0, 0.5, 1.0])
    a = ds.arrays()
    np.testing.assert_array_equal(a["timesteps"], [1000, 1000, 2000, 2000])
    np.testing.assert_array_equal(a["sessions"], [0, 0, 1, 1])
    np.testing.assert_array_equal(a["times"], [1700000000.5, 1700000001.25, 1700000100.0, 1700000101.0])
    assert a["seg0_obs"][2, 4, 1] == np.float32(2 + 4 / 8 + 1 / 64)
    assert a["seg1_obs"][0, 0, 0] == np.float32(-3.0)
    np.testing.assert_array_equal(a["seg0_mask"][3], [True, True, True, False, False])
    assert a["seg0_rewards"][3, 4] == 0.0 and a["seg0_states"][1, 2, 1] == (1 * 10 + 2 * 2 + 1) / 4
    assert ds.spaces == SPACES
    assert_same(ds, fixture_dataset())


def test_the_fixture_is_readable_with_numpy_and_json_alone():
    meta = json.loads(FIXTURE.with_suffix(".json").read_text())
    assert sorted(meta) == ["act_dim", "format", "n_queries", "obs_dim", "segment_length", "spaces", "teachers", "version"]
    with np.load(FIXTURE.with_suffix(".npz"), allow_pickle=False) as data:
        assert sorted(data.files) == sorted(
            [f"seg{j}_{k}" for j in (0, 1) for k in ("obs", "actions", "rewards", "mask", "states")]
            + ["labels", "timesteps", "sessions", "times", "teacher_ids"]
        )
        assert data["labels"].dtype == np.float32 and data["teacher_ids"].dtype == np.int64


def test_the_documented_reader_snippet_runs(tmp_path, monkeypatch):
    """The five-line reader in the module docstring works as printed."""
    block = dataset_module.__doc__.split("readable without sb3-sequel::")[1].split("\n\n")[1]
    code = "\n".join(line[4:] for line in block.splitlines())
    assert 1 < len(code.splitlines()) <= 6
    ds = make_dataset(n=6)
    ds.save(tmp_path / "preferences")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(code, scope)
    np.testing.assert_array_equal(scope["obs1"], ds.segments(1).obs)
    np.testing.assert_array_equal(scope["act0"], ds.segments(0).actions)
    np.testing.assert_array_equal(scope["y"], ds.labels)
    assert scope["who"] == ["scripted:oracle"] * 6


# ------------------------------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("suffix", ["", ".npz", ".json"])
def test_save_and_load_round_trip_every_array(tmp_path, suffix):
    ds = PreferenceDataset.merge(
        make_dataset(5, seed=1, states=True, crop_window=1),
        make_dataset(3, seed=2, teacher="human", states=True, crop_window=1),
    )
    ds.save(str(tmp_path / "prefs") + suffix)
    assert sorted(os.listdir(tmp_path)) == ["prefs.json", "prefs.npz"]
    loaded = PreferenceDataset.load(tmp_path / "prefs")
    assert_same(loaded, ds)
    assert loaded.crop_window == 1 and loaded.segment_length == 3
    meta = json.loads((tmp_path / "prefs.json").read_text())
    assert meta["format"] == FORMAT_NAME and meta["version"] == 1 and meta["n_queries"] == 8
    assert meta["created_by"].startswith("sb3-sequel ")


def test_an_empty_dataset_round_trips(tmp_path):
    PreferenceDataset(4, 2, 1).save(tmp_path / "empty")
    ds = PreferenceDataset.load(tmp_path / "empty")
    assert len(ds) == 0 and ds.segments(0).obs.shape == (0, 4, 2) and ds.labels.shape == (0,)


def test_add_validates_its_inputs():
    ds = PreferenceDataset(5, 3, 2)
    rng = np.random.default_rng(0)
    s = make_segments(rng, 2)
    with pytest.raises(ValueError, match="labels must be 0, 0.5 or 1"):
        ds.add(s, s, [0.0, np.nan])
    with pytest.raises(ValueError, match="2 and 2 segments for 3 labels"):
        ds.add(s, s, [0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="length 5"):
        ds.add(make_segments(rng, 2, length=4), make_segments(rng, 2, length=4), [0.0, 1.0])
    with pytest.raises(ValueError, match="obs_dim 3 and act_dim 2"):
        ds.add(make_segments(rng, 2, obs_dim=4), s, [0.0, 1.0])
    with pytest.raises(ValueError, match="teacher must be a name"):
        ds.add(s, s, [0.0, 1.0], teacher=3)
    with pytest.raises(ValueError, match="2 times for 1 labels"):
        ds.add(s[0], s[0], [1.0], times=[1.0, 2.0])
    assert len(ds) == 0


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(length=0, obs_dim=3, act_dim=1), "length must be in"),
        (dict(length=5, obs_dim=0, act_dim=1), "obs_dim must be in"),
        (dict(length=5, obs_dim=3, act_dim=-1), "act_dim must be in"),
        (dict(length=5.5, obs_dim=3, act_dim=1), "length must be an integer"),
        (dict(length=5, obs_dim=3, act_dim=1, crop_window=3), r"crop_window must be in \[0, 2\]"),
        (dict(length=5, obs_dim=3, act_dim=1, spaces="Box"), "spaces must be a dict"),
    ],
)
def test_constructor_arguments_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PreferenceDataset(**kwargs)


# ----------------------------------------------------------------------------------------------- merge
def test_merge_keeps_order_and_remaps_teacher_ids():
    a = make_dataset(3, seed=1, teacher="human")
    b = PreferenceDataset.merge(make_dataset(2, seed=2, teacher="scripted:noisy"), make_dataset(2, seed=3, teacher="human"))
    merged = PreferenceDataset.merge(a, b)
    assert merged.teachers == ["human", "scripted:noisy"]
    assert merged.query_teachers() == ["human"] * 3 + ["scripted:noisy"] * 2 + ["human"] * 2
    np.testing.assert_array_equal(merged.arrays()["teacher_ids"], [0, 0, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(merged.labels, np.concatenate([a.labels, b.labels]))
    np.testing.assert_array_equal(merged.segments(1).obs, np.concatenate([a.segments(1).obs, b.segments(1).obs]))
    np.testing.assert_array_equal(merged.arrays()["sessions"], [1, 1, 1, 2, 2, 3, 3])
    assert len(a) == 3 and a.teachers == ["human"]  # the inputs are unchanged


@pytest.mark.parametrize(
    "other,message",
    [
        (dict(length=6), "different length: dataset 0 has 5, dataset 1 has 6"),
        (dict(obs_dim=4), "different obs_dim"),
        (dict(act_dim=1), "different act_dim"),
        (dict(crop_window=1), "different crop_window"),
        (dict(spaces={**SPACES, "action_space": "Discrete(2)"}), "different spaces"),
    ],
)
def test_merge_refuses_incompatible_datasets(other, message):
    with pytest.raises(ValueError, match=message):
        PreferenceDataset.merge(make_dataset(2), make_dataset(2, seed=1, **other))


def test_merge_edge_cases():
    with pytest.raises(ValueError, match="at least one"):
        PreferenceDataset.merge()
    with pytest.raises(ValueError, match="argument 1 is a list"):
        PreferenceDataset.merge(make_dataset(2), [])
    # render states survive only when every part has them
    assert "seg0_states" in PreferenceDataset.merge(make_dataset(2, states=True), make_dataset(2, 1, states=True)).arrays()
    assert "seg0_states" not in PreferenceDataset.merge(make_dataset(2, states=True), make_dataset(2, 1)).arrays()
    # a dataset without a space description takes the other's; empty datasets contribute nothing
    merged = PreferenceDataset.merge(make_dataset(2, spaces=None), PreferenceDataset(5, 3, 2, SPACES))
    assert merged.spaces == SPACES and len(merged) == 2


# ----------------------------------------------------------------------------------------------- split
def test_split_is_seeded_disjoint_and_keeps_order():
    ds = make_dataset(50)
    ds.arrays()["timesteps"][:] = np.arange(50)  # a query id to follow through the split
    train, held = ds.split(0.2, seed=3)
    assert (len(train), len(held)) == (40, 10)
    ids_train, ids_held = train.arrays()["timesteps"], held.arrays()["timesteps"]
    assert np.all(np.diff(ids_train) > 0) and np.all(np.diff(ids_held) > 0)
    assert sorted(np.concatenate([ids_train, ids_held]).tolist()) == list(range(50))
    np.testing.assert_array_equal(held.segments(0).obs, ds.segments(0).obs[ids_held])
    np.testing.assert_array_equal(ds.split(0.2, seed=3)[1].arrays()["timesteps"], ids_held)
    assert not np.array_equal(ds.split(0.2, seed=4)[1].arrays()["timesteps"], ids_held)
    assert len(ds.split(0.0)[1]) == 0 and len(ds.split(1.0)[0]) == 0
    assert train.teachers == ds.teachers and held.spaces == ds.spaces
    with pytest.raises(ValueError, match=r"fraction must be in \[0.0, 1.0\]"):
        ds.split(1.5)


def test_subset_checks_indices():
    ds = make_dataset(4)
    np.testing.assert_array_equal(ds.subset([3, 0]).labels, ds.labels[[3, 0]])
    with pytest.raises(ValueError, match=r"indices must be in \[0, 4\)"):
        ds.subset([4])
    with pytest.raises(ValueError, match="must be integers"):
        ds.subset(np.array([0.5]))


# ---------------------------------------------------------------------------------------------- export
def test_export_csv_has_one_row_per_query(tmp_path):
    ds = PreferenceDataset.merge(make_dataset(3, seed=1), make_dataset(2, seed=2, teacher="human"))
    path = ds.export(tmp_path / "labels.csv")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5
    assert [r["teacher"] for r in rows] == ["scripted:oracle"] * 3 + ["human"] * 2
    assert [float(r["label"]) for r in rows] == ds.labels.tolist()
    assert [r["preferred"] for r in rows] == [{0.0: "seg0", 1.0: "seg1", 0.5: "equal"}[y] for y in ds.labels.tolist()]
    assert float(rows[4]["seg1_return"]) == pytest.approx(float(ds.segments(1).rewards[4].sum()), rel=1e-6)
    assert rows[0]["time_utc"] == "2023-11-14T22:13:20Z" and float(rows[0]["time"]) == 1.7e9
    assert int(rows[3]["session"]) == 2 and int(rows[0]["seg0_steps"]) == 5


def test_export_jsonl_is_self_contained_and_exact(tmp_path):
    ds = make_dataset(4)
    path = ds.export(tmp_path / "queries.jsonl")
    with open(path) as f:
        rows = [json.loads(line) for line in f]
    assert [r["query"] for r in rows] == [0, 1, 2, 3]
    for i, row in enumerate(rows):
        assert row["label"] == float(ds.labels[i]) and row["teacher"] == "scripted:oracle"
        for j in (0, 1):
            seg = ds.segments(j)
            np.testing.assert_array_equal(np.array(row[f"seg{j}"]["obs"], np.float32), seg.obs[i])
            np.testing.assert_array_equal(np.array(row[f"seg{j}"]["actions"], np.float32), seg.actions[i])
            assert row[f"seg{j}"]["mask"] == seg.mask[i].tolist()
    with pytest.raises(ValueError, match="format must be one of"):
        ds.export(tmp_path / "queries.parquet")


# -------------------------------------------------------------------------------------------------- bad files
def _saved(tmp_path, n=6):
    ds = make_dataset(n, states=True)
    ds.save(tmp_path / "prefs")
    return ds, tmp_path / "prefs.npz", tmp_path / "prefs.json"


def test_a_save_interrupted_between_its_files_loads_the_newer_npz_and_saves_both_again(tmp_path):
    old = make_dataset(4, seed=1)
    old.save(tmp_path / "prefs")
    stale_json = (tmp_path / "prefs.json").read_text()
    new = PreferenceDataset.merge(old, make_dataset(3, seed=2))  # the same teacher: only the count differs
    new.save(tmp_path / "prefs", overwrite=True)
    (tmp_path / "prefs.json").write_text(stale_json)  # as a kill right after the .npz's rename leaves it
    with pytest.warns(UserWarning, match=r"prefs.json says 4 queries but .*prefs.npz holds 7: a save was interrupted"):
        loaded = PreferenceDataset.load(tmp_path / "prefs")
    assert_same(loaded, new)
    loaded.save(tmp_path / "prefs")  # its own files: replaced, and both halves agree again
    assert json.loads((tmp_path / "prefs.json").read_text())["n_queries"] == 7
    # a .npz with a teacher the .json does not name cannot be told from foreign arrays: still refused
    PreferenceDataset.merge(new, make_dataset(2, seed=3, teacher="human")).save(tmp_path / "other")
    (tmp_path / "other.json").write_text(stale_json)
    with pytest.raises(ValueError, match=r"other.npz holds 9 queries but .*says 4"):
        PreferenceDataset.load(tmp_path / "other")


def test_truncated_npz_is_a_clear_error(tmp_path):
    _, npz, _ = _saved(tmp_path)
    npz.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"prefs.npz is not a readable preference array file \(truncated or corrupted\)"):
        PreferenceDataset.load(tmp_path / "prefs")


def test_corrupted_bytes_inside_the_npz_are_detected(tmp_path):
    _, npz, _ = _saved(tmp_path)
    with zipfile.ZipFile(npz) as z:
        info = z.getinfo("seg0_obs.npy")
    data = bytearray(npz.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200  # inside the array's payload
    data[start : start + 8] = b"\xff" * 8
    npz.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="truncated or corrupted"):
        PreferenceDataset.load(tmp_path / "prefs")


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda text: text[: len(text) // 2], "prefs.json is not valid JSON"),
        (lambda text: "\udcff", "prefs.json is not valid JSON"),
        (lambda text: "[1, 2]", "not an sb3-sequel preference dataset"),
        (lambda text: text.replace(FORMAT_NAME, "imitation.preferences"), "format='imitation.preferences'"),
        (lambda text: re.sub(r'"version": 1', '"version": 2', text), "format version 2, written by a newer sb3-sequel"),
        (lambda text: re.sub(r'"version": 1', '"version": "1"', text), "invalid format version '1'"),
        (lambda text: re.sub(r'"version": 1', '"version": true', text), "invalid format version True"),
        (lambda text: re.sub(r'"n_queries": 6', '"n_queries": 7', text), "prefs.npz holds 6 queries but .*says 7"),
        (
            lambda text: re.sub(r'"obs_dim": 3', '"obs_dim": 4', text),
            r"'seg0_obs' has shape \(6, 5, 3\), expected \(6, 5, 4\)",
        ),
        (
            lambda text: re.sub(r'"segment_length": 5', '"segment_length": -5', text),
            "'segment_length' must be an integer >= 1",
        ),
        (lambda text: re.sub(r'"scripted:oracle"', "7", text), "'teachers' must be a list of names"),
    ],
)
def test_bad_metadata_is_a_clear_error(tmp_path, edit, message):
    _, _, js = _saved(tmp_path)
    text = edit(js.read_text())
    js.write_bytes(text.encode("utf-8", "surrogateescape"))
    with pytest.raises(ValueError, match=message):
        PreferenceDataset.load(tmp_path / "prefs")


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda a: a.pop("labels"), "has no array 'labels'"),
        (lambda a: a.__setitem__("labels", np.float32(1.0)), "array 'labels' is a single value, expected one row"),
        (lambda a: a.pop("seg1_states"), "render states for only one of the two segments"),
        (lambda a: a.__setitem__("labels", np.full(6, 0.3, np.float32)), "labels must be 0, 0.5 or 1"),
        (lambda a: a.__setitem__("teacher_ids", np.full(6, 5)), "teacher_ids must index the 1 teachers"),
        (lambda a: a.__setitem__("seg0_mask", np.full((6, 5), "x")), "'seg0_mask' has dtype <U1, expected bool"),
        (lambda a: a.__setitem__("seg0_rewards", np.zeros((6, 4), np.float32)), r"'seg0_rewards' has shape \(6, 4\)"),
    ],
)
def test_inconsistent_arrays_are_a_clear_error(tmp_path, change, message):
    ds, npz, _ = _saved(tmp_path)
    arrays = dict(ds.arrays())
    change(arrays)
    np.savez(npz, **arrays)
    with pytest.raises(ValueError, match=message):
        PreferenceDataset.load(tmp_path / "prefs")


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no preference dataset at"):
        PreferenceDataset.load(tmp_path / "nothing")
    _, npz, _ = _saved(tmp_path)
    npz.unlink()
    with pytest.raises(FileNotFoundError, match="prefs.npz are missing"):
        PreferenceDataset.load(tmp_path / "prefs")


def test_an_unreadable_dataset_is_never_overwritten_silently(tmp_path):
    _, npz, js = _saved(tmp_path)
    npz.write_bytes(npz.read_bytes()[:100])
    damaged = (npz.read_bytes(), js.read_bytes())
    with pytest.raises(ValueError):
        PreferenceDataset.load(tmp_path / "prefs")
    fresh = make_dataset(2, seed=5)
    with pytest.raises(ValueError, match="refusing to overwrite .*prefs.npz/.json.*pass overwrite=True"):
        fresh.save(tmp_path / "prefs")
    assert (npz.read_bytes(), js.read_bytes()) == damaged
    fresh.save(tmp_path / "prefs", overwrite=True)
    assert_same(PreferenceDataset.load(tmp_path / "prefs"), fresh)


def test_half_a_dataset_or_a_foreign_file_is_not_overwritten(tmp_path):
    (tmp_path / "a.npz").write_bytes(b"not mine")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        make_dataset(2).save(tmp_path / "a")
    assert (tmp_path / "a.npz").read_bytes() == b"not mine"
    _saved(tmp_path)
    (tmp_path / "prefs.npz").unlink()
    with pytest.raises(ValueError, match="refusing to overwrite"):
        make_dataset(2).save(tmp_path / "prefs")


def test_saving_again_replaces_own_files_and_another_dataset_only_when_told(tmp_path):
    ds = make_dataset(3)
    for _ in range(3):  # the callback saves after every session
        ds.add(ds.segments(0)[0], ds.segments(1)[0], [1.0])
        ds.save(tmp_path / "prefs")
    assert len(PreferenceDataset.load(tmp_path / "prefs")) == 6
    other = make_dataset(1, seed=9)
    before = {s: (tmp_path / f"prefs{s}").read_bytes() for s in (".npz", ".json")}
    with pytest.raises(ValueError, match=r"prefs.npz/.json: it holds another preference dataset \(6 queries\)"):
        other.save(tmp_path / "prefs")  # it may be the only copy of someone's answers
    assert {s: (tmp_path / f"prefs{s}").read_bytes() for s in (".npz", ".json")} == before
    other.save(tmp_path / "prefs", overwrite=True)
    assert len(PreferenceDataset.load(tmp_path / "prefs")) == 1
    loaded = PreferenceDataset.load(tmp_path / "prefs")
    (tmp_path / "prefs.npz").write_bytes(b"damaged after the load")
    with pytest.raises(ValueError, match="refusing to overwrite"):  # the object knows what it read: this is not it
        loaded.save(tmp_path / "prefs")


if __name__ == "__main__":  # regenerate the committed fixture (only if it is lost: it must never change)
    DATA_DIR.mkdir(exist_ok=True)
    write_v1_fixture(FIXTURE)
    print(f"wrote {FIXTURE}.npz/.json", file=sys.stderr)


def test_infinite_answer_times_are_refused_when_added():
    from sb3_sequel.segments import Segments

    n, length = 2, 4
    seg = Segments(np.zeros((n, length, 3), np.float32), np.zeros((n, length, 2), np.float32),
                   np.zeros((n, length), np.float32), np.ones((n, length), bool))  # fmt: skip
    ds = PreferenceDataset(length, 3, 2)
    with pytest.raises(ValueError, match=r"times must be finite unix times, got \[inf\]"):
        ds.add(seg, seg, np.array([0.0, 1.0]), times=np.array([1.0, np.inf]))
    assert len(ds) == 0


# ------------------------------------------------------------------------ facts the mutation run found untested
def test_an_empty_dataset_holds_arrays_of_the_canonical_dtypes_and_shapes():
    arrays = PreferenceDataset(5, 3, 2, SPACES).arrays()
    for s in ("seg0_", "seg1_"):
        assert (arrays[s + "obs"].dtype, arrays[s + "obs"].shape) == (np.float32, (0, 5, 3))
        assert (arrays[s + "actions"].dtype, arrays[s + "actions"].shape) == (np.float32, (0, 5, 2))
        assert (arrays[s + "rewards"].dtype, arrays[s + "rewards"].shape) == (np.float32, (0, 5))
        assert (arrays[s + "mask"].dtype, arrays[s + "mask"].shape) == (np.bool_, (0, 5))


def test_subset_takes_negative_indices_down_to_minus_n_and_any_index_shape():
    ds = make_dataset(4)
    np.testing.assert_array_equal(ds.subset([-4, -1]).labels, ds.labels[[0, 3]])
    np.testing.assert_array_equal(ds.subset(np.array([[3], [0]])).segments(0).obs, ds.segments(0).obs[[3, 0]])
    with pytest.raises(ValueError, match=r"indices must be in \[0, 4\), got values from -5 to -5"):
        ds.subset([-5])


def test_split_defaults_hold_out_a_fifth_with_seed_0_and_the_seed_is_checked():
    ds = make_dataset(50)
    ds.arrays()["timesteps"][:] = np.arange(50)
    train, held = ds.split()
    assert (len(train), len(held)) == (40, 10)
    np.testing.assert_array_equal(held.arrays()["timesteps"], ds.split(0.2, seed=0)[1].arrays()["timesteps"])
    assert not np.array_equal(held.arrays()["timesteps"], ds.split(0.2, seed=1)[1].arrays()["timesteps"])
    with pytest.raises(ValueError, match=r"^seed must be"):
        ds.split(seed=-1)


def test_merge_counts_every_non_empty_part_and_drops_render_states_of_different_sizes():
    one, empty = make_dataset(1), PreferenceDataset(5, 3, 2, SPACES)
    assert len(PreferenceDataset.merge(one, make_dataset(2, seed=1))) == 3  # a one-query part counts
    assert len(PreferenceDataset.merge(empty, one, make_dataset(2, seed=1))) == 3  # an empty part is passed over
    with pytest.raises(ValueError, match=r"^merge needs at least one PreferenceDataset$"):
        PreferenceDataset.merge()
    assert PreferenceDataset.merge(make_dataset(2, spaces=None), make_dataset(1, spaces=None)).spaces is None
    rng = np.random.default_rng(1)
    s0, s1 = make_segments(rng, 2), make_segments(rng, 2)
    big = PreferenceDataset(5, 3, 2, SPACES)  # render states of 6 values per step instead of 4
    s0.states, s1.states = np.zeros((2, 5, 6)), np.ones((2, 5, 6))
    big.add(s0, s1, np.zeros(2, np.float32))
    merged = PreferenceDataset.merge(make_dataset(2, states=True), big)
    assert len(merged) == 4 and "seg0_states" not in merged.arrays() and "seg1_states" not in merged.arrays()
    np.testing.assert_array_equal(merged.segments(1).obs[2:], big.segments(1).obs)


def test_render_states_of_only_one_segment_are_dropped_and_the_dataset_saves_and_loads(tmp_path):
    rng = np.random.default_rng(2)
    with_states, without = make_segments(rng, 3, states=True), make_segments(rng, 3)
    odd = make_segments(rng, 3)
    odd.states = np.zeros((3, 5, 6))  # 6 values per step beside 4
    for seg0, seg1 in ((with_states, without), (without, with_states), (with_states, odd)):
        ds = PreferenceDataset(5, 3, 2, SPACES)
        ds.add(seg0, seg1, np.ones(3, np.float32))
        assert "seg0_states" not in ds.arrays() and "seg1_states" not in ds.arrays()
        ds.save(tmp_path / "one", overwrite=True)  # before: a file that load refused
        loaded = PreferenceDataset.load(tmp_path / "one")
        np.testing.assert_array_equal(loaded.segments(0).obs, seg0.obs)
    both = PreferenceDataset(5, 3, 2, SPACES)
    both.add(with_states, make_segments(rng, 3, states=True), np.ones(3, np.float32))
    np.testing.assert_array_equal(both.arrays()["seg0_states"], with_states.states)


def test_from_state_keeps_spaces_and_crop_window_and_trusts_its_arrays_for_the_count():
    ds = make_dataset(3, crop_window=1, length=7)
    back = PreferenceDataset.from_state(ds.state())
    assert (back.spaces, back.crop_window, len(back)) == (SPACES, 1, 3)
    state = ds.state()
    state["metadata"] = {k: v for k, v in state["metadata"].items() if k != "crop_window"}
    assert PreferenceDataset.from_state(state).crop_window == 0  # a state of the first format had none
    state = ds.state()
    state["metadata"] = {**state["metadata"], "n_queries": 99}  # the arrays say how many queries there are
    assert len(PreferenceDataset.from_state(state)) == 3
    state = ds.state()
    state["arrays"] = {k: v for k, v in state["arrays"].items() if k != "seg1_mask"}
    with pytest.raises(ValueError, match=r"^the dataset state\.npz has no array 'seg1_mask'"):
        PreferenceDataset.from_state(state)


def test_export_csv_is_exactly_the_documented_table(tmp_path):
    ds = PreferenceDataset.merge(make_dataset(2, seed=1), make_dataset(1, seed=2, teacher="human"))
    raw = Path(ds.export(tmp_path / "labels.csv")).read_bytes().decode()
    assert "\r" not in raw and raw.endswith("\n")
    lines = raw.splitlines()
    assert lines[0] == ("query,label,preferred,teacher,timestep,session,time,time_utc,seg0_return,seg1_return,"
                        "seg0_steps,seg1_steps")  # fmt: skip
    a = ds.arrays()
    for i, line in enumerate(lines[1:]):
        r0, r1 = (float(a[f"seg{j}_rewards"][i].sum(dtype=np.float64)) for j in (0, 1))
        y = float(a["labels"][i])
        expected = [str(i), repr(y), {0.0: "seg0", 1.0: "seg1", 0.5: "equal"}[y], ds.query_teachers()[i],
                    str(int(a["timesteps"][i])), str(int(a["sessions"][i])), repr(float(a["times"][i])),
                    ("2023-11-14T22:13:20Z", "2023-11-14T22:13:21Z", "2023-11-14T22:13:20Z")[i], repr(r0), repr(r1),
                    "5", "5"]  # fmt: skip
        assert line.split(",") == expected
    assert len(lines) == 4


def test_export_jsonl_names_every_field_and_ends_each_line(tmp_path):
    ds = make_dataset(2, seed=3)
    raw = Path(ds.export(tmp_path / "q.jsonl")).read_text()
    assert raw.endswith("}\n") and raw.count("\n") == 2
    row = json.loads(raw.splitlines()[1])
    assert sorted(row) == ["label", "query", "seg0", "seg1", "session", "teacher", "time", "timestep"]
    assert (row["timestep"], row["session"], row["time"]) == (300, 3, 1.7e9 + 1)
    assert sorted(row["seg0"]) == ["actions", "mask", "obs", "rewards"]
    assert Path(PreferenceDataset(5, 3, 2, SPACES).export(tmp_path / "none.jsonl")).read_text() == ""


def test_export_jsonl_refuses_a_value_json_cannot_hold_and_names_the_query(tmp_path):
    rng = np.random.default_rng(4)
    ds = PreferenceDataset(5, 3, 2, SPACES)
    seg0, seg1 = make_segments(rng, 3), make_segments(rng, 3)
    seg1.obs[2, 1, 0] = np.nan  # recorded with check_finite=False
    ds.add(seg0, seg1, np.array([0.0, 1.0, 0.5]), teacher="human", timestep=0, session=1)
    out = tmp_path / "q.jsonl"
    with pytest.raises(ValueError, match=r"^query 2 holds a NaN or infinite value, which JSON cannot represent: "
                                         r"leave it out \(subset\) or export as csv$"):  # fmt: skip
        ds.export(out)
    assert not out.exists()  # nothing half-written
    with open(ds.export(tmp_path / "q.csv"), newline="") as f:
        assert len(list(csv.DictReader(f))) == 3  # csv has no segment values: it is written


def test_info_counts_labels_teachers_sessions_and_the_time_span():
    rng = np.random.default_rng(3)
    ds = PreferenceDataset(5, 3, 2, SPACES, crop_window=1)
    empty = ds.info()
    assert empty["n_queries"] == 0 and empty["labels"] == {"seg0_preferred": 0, "seg1_preferred": 0, "equal": 0}
    assert (empty["first_answer"], empty["last_answer"], empty["sessions"], empty["teachers"]) == (None, None, [], {})
    ds.add(make_segments(rng, 3), make_segments(rng, 3), np.array([0.0, 1.0, 1.0]), teacher="human:web",
           timestep=10, session=4, times=np.array([20.0, 30.0, 25.0]))  # fmt: skip
    ds.add(make_segments(rng, 4), make_segments(rng, 4), np.array([0.5, 0.0, 0.0, 0.0]), teacher="scripted:oracle",
           timestep=20, session=2, times=np.array([12.0, 40.0, 13.0, 14.0]))  # fmt: skip
    info = ds.info()
    assert info == {
        "n_queries": 7,
        "segment_length": 3,
        "stored_length": 5,
        "crop_window": 1,
        "obs_dim": 3,
        "act_dim": 2,
        "labels": {"seg0_preferred": 4, "seg1_preferred": 2, "equal": 1},
        "teachers": {"human:web": 3, "scripted:oracle": 4},
        "sessions": [2, 4],
        "first_answer": 12.0,
        "last_answer": 40.0,
        "has_render_states": False,
        "spaces": SPACES,
    }
    json.dumps(info)  # JSON-able as documented
    assert make_dataset(4, states=True).info()["has_render_states"] is True
    # a subset keeps the teachers list: one without answers in it counts 0, the last one too
    assert ds.subset([0, 1, 2]).info()["teachers"] == {"human:web": 3, "scripted:oracle": 0}


def test_answers_with_render_states_of_two_widths_concatenate_save_and_load(tmp_path):
    """A run resumed from a checkpoint whose render states lack the episode's layout (27 values) asks new queries
    with 30: the first session after the resume failed to concatenate them, and a dataset holding the NaN padding
    was refused as invalid (drop_invalid=True dropped every answer)."""
    from sb3_sequel.segments import SegmentBuffer

    def segs(width, value):
        return Segments(np.zeros((1, 2, 1), np.float32), np.zeros((1, 2, 1), np.float32), np.zeros((1, 2), np.float32),
                        np.ones((1, 2), bool), np.full((1, 2, width), value))  # fmt: skip

    before = PreferenceDataset(2, 1, 1)
    before.add(segs(27, 1.0), segs(27, 1.0), np.array([1.0]), "oracle")
    before.save(tmp_path / "prefs")
    resumed = PreferenceDataset.load(tmp_path / "prefs")
    pool = SegmentBuffer(capacity=3, length=2, obs_dim=1, act_dim=1)
    pool.add(segs(27, 1.0))
    pool.add(segs(30, 2.0))  # the buffer pads the older one with NaN
    both = pool.get(np.arange(2))
    resumed.add(both[np.array([0])], both[np.array([1])], np.array([0.0]), "oracle")  # before: "dimension 2 ... 27 ... 30"
    states = resumed.segments(0).states
    assert states.shape == (2, 2, 30) and np.isnan(states[:, :, 27:]).all()
    resumed.save(tmp_path / "prefs")
    again = PreferenceDataset.load(tmp_path / "prefs")  # before: "'seg0_states' holds NaN or infinite values"
    np.testing.assert_array_equal(again.labels, [1.0, 0.0])
    assert len(PreferenceDataset.load(tmp_path / "prefs", drop_invalid=True)) == 2  # before: 0


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_merge_refuses_a_link_to_a_dataset_it_already_names(tmp_path, link, capsys):
    from sb3_sequel.offline import dataset_main

    make_dataset(6).save(tmp_path / "a")
    for suffix in (".npz", ".json"):
        make = os.symlink if link == "symlink" else os.link
        make(tmp_path / f"a{suffix}", tmp_path / f"c{suffix}")
    code = dataset_main(["merge", str(tmp_path / "out"), str(tmp_path / "a"), str(tmp_path / "c")])
    assert code != 0 and "names a dataset more than once" in capsys.readouterr().err
    assert not (tmp_path / "out.npz").exists()


def test_an_npz_member_larger_than_its_header_says_or_unknown_is_refused_before_it_is_read(tmp_path):
    import zipfile

    make_dataset(4).save(tmp_path / "prefs")
    npz = tmp_path / "prefs.npz"
    with zipfile.ZipFile(npz, "a", compression=zipfile.ZIP_DEFLATED) as archive:  # 64 MB of zeros, ~64 kB deflated
        archive.writestr("padding.npy", b"\0" * (64 << 20))
    with pytest.raises(ValueError, match="unknown member 'padding.npy'"):
        PreferenceDataset.load(tmp_path / "prefs")
    make_dataset(4).save(tmp_path / "lying", overwrite=True)
    lying = tmp_path / "lying.npz"
    with np.load(lying) as data:
        arrays = {k: data[k] for k in data.files}
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arrays["labels"])
    with zipfile.ZipFile(lying, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key, value in arrays.items():
            if key != "labels":
                inner = io.BytesIO()
                np.lib.format.write_array(inner, value)
                archive.writestr(key + ".npy", inner.getvalue())
        archive.writestr("labels.npy", buf.getvalue() + b"\0" * (8 << 20))  # more bytes than (4,) float32
    with pytest.raises(ValueError, match=r"member 'labels.npy' holds \d+ bytes where its header .* says \d+"):
        PreferenceDataset.load(tmp_path / "lying")

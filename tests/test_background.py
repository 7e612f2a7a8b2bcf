"""The background training: a forked worker process gives the thread's numbers, fails loudly, loses no answer."""

import os
import signal
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceDataset, PreferenceRewardWrapper, RewardModel
from sb3_sequel.augment import SynthesizedPool
from sb3_sequel.schedule import BackgroundTraining, Stage, resolve_worker
from sb3_sequel.session import Session
from sb3_sequel.trainer import PairTensors

SMALL = dict(hidden_sizes=(32, 32), eval_queries=100, segment_length=20, min_segments=10, verbose=0)
LOOP = dict(max_feedback=60, queries_per_session=20, feedback_freq=512, background_lag=256, vae_max_error=1e9,
            vae_max_steps=5, vae_epochs=1)  # fmt: skip
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the process worker is forked")


def learn(worker, augmentation, timesteps=2048, save_path=None, before_learn=None):
    env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=0, policy_kwargs=dict(net_arch=[16]))
    cb = PreferenceCallback(augmentation=augmentation, background_worker=worker, save_path=save_path, **LOOP, **SMALL)
    if before_learn is not None:
        before_learn(cb)
    model.learn(timesteps, callback=cb)
    return cb, model


def logged(history):
    """What the sessions logged but the times and the worker's whereabouts."""
    return [{k: v for k, v in h.items() if "seconds" not in k and k != "background_process"} for h in history]


def same_numbers(a, b):
    assert a.keys() == b.keys()
    return all(a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])) for k in a)


@linux_only
@pytest.mark.parametrize("augmentation", ["sequel", "surf"])
def test_the_worker_process_gives_the_numbers_of_the_thread(augmentation):
    torch.set_num_threads(1)  # the worker trains on one torch thread: so does the thread here
    thread, thread_agent = learn("thread", augmentation)
    process, process_agent = learn("process", augmentation)
    # three sessions, the later ones in the background: on the thread in this process, forked in the other
    assert len(thread.history) == len(process.history) == 3
    assert [h.get("background_process") for h in thread.history[1:]] == [0.0, 0.0]
    assert [h.get("background_process") for h in process.history[1:]] == [1.0, 1.0]
    for a, b in zip(logged(thread.history), logged(process.history), strict=True):
        assert same_numbers(a, b)
    if augmentation == "surf":  # what the pseudo-labeler counted in the worker reached the log
        assert 0.0 < process.history[-1]["pseudo_label_acceptance"] <= 1.0
    else:
        assert process.history[-1]["synthesized_pairs"] > 0
    # the reward model, the VAE, D_u, the generators and the agent trained on the rewards: the same, bit for bit
    ra, rb = thread.reward_model.state(), process.reward_model.state()
    assert ra["n_updates"] == rb["n_updates"] > 0
    assert all(torch.equal(ra["ensemble"][k], rb["ensemble"][k]) for k in ra["ensemble"])
    assert torch.equal(ra["generator"], rb["generator"])
    assert torch.equal(thread.torch_generator.get_state(), process.torch_generator.get_state())
    if augmentation == "sequel":
        va, vb = thread.learner.vae.state_dict(), process.learner.vae.state_dict()
        assert int(va["n_updates"]) == int(vb["n_updates"]) > 0
        assert all(torch.equal(va[k], vb[k]) for k in va)
        da, db = thread.learner.synthesized, process.learner.synthesized
        assert len(da) == len(db) == da.total_added == db.total_added == 60
        assert all(torch.equal(getattr(da.pairs, k), getattr(db.pairs, k)) for k in ("f0", "m0", "f1", "m1", "labels"))
    pa, pb = thread_agent.policy.state_dict(), process_agent.policy.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


@linux_only
def test_a_failure_in_the_worker_is_raised_at_the_join_with_its_traceback_and_the_answers_are_on_disk(tmp_path):
    def break_synthesis(cb):
        synthesize = cb.learner.synthesize

        def broken(*args, **kwargs):  # the second session's synthesis fails (the first one's filled D_u)
            if len(cb.learner.synthesized):
                raise FloatingPointError("the decoder gave NaN")
            return synthesize(*args, **kwargs)

        cb.learner.synthesize = broken  # the worker is a fork: it has the broken method too

    failed = r"reward training of session \d+ failed \(.*\); the preference data on disk is complete"
    with pytest.raises(RuntimeError, match=failed) as info:
        learn("process", "sequel", save_path=tmp_path, before_learn=break_synthesis)
    cause = info.value.__cause__
    assert type(cause).__name__ == "WorkerError"
    assert "FloatingPointError: the decoder gave NaN" in str(cause) and "broken" in str(cause)
    # the first session's 20 answers and the second's, saved before its training went to the worker
    assert len(PreferenceDataset.load(tmp_path / "preferences")) == 40


@linux_only
def test_a_worker_that_dies_without_a_word_is_an_error_not_a_hang():
    background = BackgroundTraining("process")
    session = Session(index=0, timestep=0, started=0.0, pool=None, n_queries=0)  # type: ignore[arg-type]
    background.start(session, [Stage(lambda: os._exit(3))], 100)
    assert not background.due(99) and background.due(100)
    with pytest.raises(RuntimeError) as info:
        background.join()
    assert "exit code 3 and sent nothing" in str(info.value.__cause__)
    assert background.pending is None


@linux_only
@pytest.mark.parametrize("worker", ["thread", "process"])
def test_the_reward_is_joined_first_and_the_later_stage_goes_on(worker, tmp_path):
    flag = tmp_path / "go"

    def later():
        while not flag.exists():  # until the test lets it finish
            time.sleep(0.01)
        return {"vae_seconds": 2.0, "pid": float(os.getpid())}

    background = BackgroundTraining(worker)
    session = Session(index=0, timestep=0, started=0.0, pool=None, n_queries=0)  # type: ignore[arg-type]
    stages = [Stage(lambda: {"loss": 0.5}, lambda out: {**out, "sent": 1.0}, lambda got: {"loss": got["loss"]}),
              Stage(later)]  # fmt: skip
    background.start(session, stages, 10)
    assert background.due(10) and not background.reward_taken_over() and not background.finished()
    assert background.join_reward()[1] == {"loss": 0.5}  # through export and apply in the process, as is on the thread
    assert background.reward_taken_over() and not background.due(10)
    time.sleep(0.2)
    assert not background.finished()  # the later stage is still waiting
    flag.touch()
    deadline = time.time() + 30
    while not background.finished() and time.time() < deadline:
        time.sleep(0.01)
    joined, merged, _ = background.join()
    assert joined is session and background.pending is None
    assert merged["loss"] == 0.5 and merged["vae_seconds"] == 2.0
    assert (merged["pid"] != os.getpid()) == (worker == "process")
    # a failing stage after the reward: the error comes at the join, the work is dropped
    background.start(session, [Stage(dict), Stage(lambda: 1 / 0)], 0)
    background.join_reward()
    with pytest.raises(RuntimeError, match=r"reward training of session \d+ failed") as info:
        background.join()
    cause = info.value.__cause__  # the exception itself from the thread, its traceback from the process
    assert isinstance(cause, ZeroDivisionError) if worker == "thread" else "ZeroDivisionError" in str(cause)
    assert background.pending is None


@linux_only
def test_a_ctrl_c_that_reaches_the_worker_leaves_it_to_finish_its_session(tmp_path):
    # a terminal's Ctrl-C goes to the whole process group; the agent handles it (RL Zoo's training end joins the
    # session and saves it), so the worker must not die of it with the session's training half done
    flag, started = tmp_path / "go", tmp_path / "started"

    def reward():
        started.touch()
        while not flag.exists():
            time.sleep(0.01)
        return {"loss": 0.25}

    background = BackgroundTraining("process")
    session = Session(index=0, timestep=0, started=0.0, pool=None, n_queries=0)  # type: ignore[arg-type]
    background.start(session, [Stage(reward)], 0)
    process = background.pending.process[0]
    deadline = time.time() + 30
    while not started.exists() and time.time() < deadline:  # the worker is inside the stage
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGINT)
    time.sleep(0.2)
    assert process.is_alive()
    flag.touch()
    assert background.join()[1]["loss"] == 0.25


def test_where_the_background_runs_is_checked(monkeypatch):
    with pytest.raises(ValueError, match=r"worker must be 'thread' or 'process', got 'fork'"):
        BackgroundTraining("fork")
    with pytest.raises(ValueError, match=r"background_worker must be one of .*'auto'.*'process'.*'thread'.*got 'fork'"):
        PreferenceCallback(background_worker="fork")
    with pytest.raises(ValueError, match="stages must hold at least one stage"):
        BackgroundTraining("process").start(None, [], 0)  # type: ignore[arg-type]
    assert resolve_worker("thread", "cpu") == "thread"
    if sys.platform.startswith("linux"):
        assert resolve_worker("auto", "cpu") == resolve_worker("process", "cpu") == "process"
    import multiprocessing

    monkeypatch.setattr(multiprocessing, "get_all_start_methods", lambda: ["spawn"])
    assert resolve_worker("auto", "cpu") == "thread"
    with pytest.raises(ValueError, match=r"background_worker='process' cannot run here \(this platform cannot fork"):
        resolve_worker("process", "cpu")


def pairs_of(*values):
    f = torch.tensor(values, dtype=torch.float32).view(-1, 1, 1)
    return PairTensors(f, torch.ones(len(values), 1), f + 10, torch.ones(len(values), 1), torch.zeros(len(values)))


def test_a_pool_tells_the_pairs_added_since_and_they_rebuild_it():
    pool = SynthesizedPool(capacity=4)
    pool.add(pairs_of(0, 1))
    copy = SynthesizedPool(capacity=4)
    copy.load_state(pool.state())
    before = pool.total_added
    pool.add(pairs_of(2))
    pool.add(pairs_of(3, 4))  # the oldest pair is dropped
    assert pool.total_added == 5 and before == 2
    assert pool.added_since(before).f0.view(-1).tolist() == [2.0, 3.0, 4.0]
    assert pool.added_since(5).f0.shape[0] == 0 and pool.added_since(0).f0.view(-1).tolist() == [1.0, 2.0, 3.0, 4.0]
    copy.add(pool.added_since(before))
    assert copy.pairs.f0.view(-1).tolist() == pool.pairs.f0.view(-1).tolist() == [1.0, 2.0, 3.0, 4.0]
    assert copy.pairs.f1.view(-1).tolist() == [11.0, 12.0, 13.0, 14.0]
    # more added than it holds: the whole pool is new
    pool.add(pairs_of(5, 6, 7, 8, 9))
    assert pool.added_since(5).f0.view(-1).tolist() == [6.0, 7.0, 8.0, 9.0]
    with pytest.raises(ValueError, match="total_added must be at most 10"):
        pool.added_since(11)
    # the count is part of the state (a state without it counts what it holds)
    back = SynthesizedPool()
    back.load_state(pool.state())
    assert back.total_added == 10
    back.load_state({k: v for k, v in pool.state().items() if k != "total_added"})
    assert back.total_added == 4


def test_a_reward_model_takes_over_a_state_in_place_and_refuses_another_config():
    a, b = RewardModel(3, 1, hidden_sizes=(8,), seed=0), RewardModel(3, 1, hidden_sizes=(8,), seed=0)
    obs, act = np.ones((2, 3), np.float32), np.ones((2, 1), np.float32)
    paid = b.snapshot
    with torch.no_grad():
        for p in b.ensemble.parameters():
            p.add_(0.5)
    b.n_updates = 7
    assert not torch.equal(next(a.ensemble.parameters()), next(b.ensemble.parameters()))
    a.assign(b.state())
    assert a.n_updates == 7
    assert all(torch.equal(x, y) for x, y in zip(a.ensemble.state_dict().values(), b.ensemble.state_dict().values()))
    # nothing shared: moving one moves not the other
    with torch.no_grad():
        next(b.ensemble.parameters()).add_(1.0)
    assert not torch.equal(next(a.ensemble.parameters()), next(b.ensemble.parameters()))
    assert b.snapshot is paid and np.array_equal(b.snapshot.predict(obs, act), paid.predict(obs, act))
    with pytest.raises(ValueError, match="the state is of a reward model with config"):
        a.assign(RewardModel(3, 1, hidden_sizes=(16,), seed=0).state())


@pytest.mark.parametrize("worker", [pytest.param("process", marks=linux_only), "thread"])
def test_a_session_s_fresh_pairs_are_judged_by_the_worker_not_on_the_agent_s_thread(worker, monkeypatch):
    """From the second session on, ``eval_accuracy`` is computed where the reward training runs (the agent only draws
    the pairs): in the worker process (whose calls this process never sees) or on the worker thread; the number is
    the accuracy of the reward model before the session's training on those pairs."""
    import threading

    from sb3_sequel.learner import PreferenceLearner

    where, drawn, real_accuracy, real_draw = [], [], RewardModel.accuracy, PreferenceLearner.eval_queries

    def accuracy(self, *args, **kwargs):
        out = real_accuracy(self, *args, **kwargs)
        where.append((os.getpid(), threading.current_thread() is threading.main_thread(), out))
        return out

    def draw(self, *args, **kwargs):  # the pairs, and the accuracy of the model that is about to train on them
        pairs = real_draw(self, *args, **kwargs)
        drawn.append(real_accuracy(self.reward_model, *pairs))
        return pairs

    monkeypatch.setattr(RewardModel, "accuracy", accuracy)
    monkeypatch.setattr(PreferenceLearner, "eval_queries", draw)
    cb, _ = learn(worker, "none")
    judged = [h["eval_accuracy"] for h in cb.history[1:]]
    assert len(cb.history) == 3 and len(judged) == 2 and "eval_accuracy" not in cb.history[0]
    assert judged == drawn  # the model before the session's training, on the pairs the agent drew
    if worker == "process":
        assert where == []  # judged in the forked worker only
    else:
        assert [(pid, main) for pid, main, _ in where] == [(os.getpid(), False)] * 2
        assert [a for _, _, a in where] == judged

"""Per-step cost of the wrapper on Hopper-v5, one env, outside PPO (2026-12-18): plain DummyVecEnv, the wrapper paying a
3 x 3x64 reward snapshot, and with segment recording; then the snapshot's forward alone and a cProfile of 3,000 steps.

Run with the code to measure on the path: ``PYTHONPATH=<checkout> python step_microbench_2026-12-18.py`` (the README
gives the figures for HEAD and for a snapshot of ecf8b74).
"""

import time, numpy as np, gymnasium as gym, torch
torch.set_num_threads(1)
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.monitor import Monitor
from sb3_sequel import PreferenceRewardWrapper, RewardModel
from sb3_sequel.segments import SegmentBuffer, SegmentRecorder
N=8000
def bench(v, tag):
    v.reset(); rng=np.random.default_rng(0); acts=rng.uniform(-1,1,(N,1,3)).astype(np.float32)
    t=time.perf_counter()
    for i in range(N): v.step(acts[i])
    dt=(time.perf_counter()-t)/N*1e6; print(f"{tag}: {dt:.1f} us/step"); return dt
base=bench(DummyVecEnv([lambda: Monitor(gym.make("Hopper-v5"))]), "plain")
w=PreferenceRewardWrapper(DummyVecEnv([lambda: Monitor(gym.make("Hopper-v5"))]))
rm=RewardModel(w.flattener.obs_dim, w.flattener.act_dim, n_members=3, hidden_sizes=(64,64,64)); w.set_reward_model(rm)
bench(w, "wrapper+snapshot")
w.recorder=SegmentRecorder(1, SegmentBuffer(1000, 50, w.flattener.obs_dim, w.flattener.act_dim))
bench(w, "wrapper+snapshot+recorder")
x=np.zeros((1,w.flattener.input_dim),np.float32); snap=rm.snapshot
t=time.perf_counter()
for i in range(N): snap.member_rewards(x)
print("snapshot.member_rewards", (time.perf_counter()-t)/N*1e6)
o=np.zeros((1,11),np.float32)
t=time.perf_counter()
for i in range(N): w.flattener.flatten_obs(o,1)
print("flatten_obs", (time.perf_counter()-t)/N*1e6)
import cProfile, pstats
pr=cProfile.Profile(); w.reset(); pr.enable()
for i in range(3000): w.step(np.zeros((1,3),np.float32))
pr.disable(); pstats.Stats(pr).sort_stats("tottime").print_stats(16)

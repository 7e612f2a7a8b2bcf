# PPO settings for a first run on two CPU cores: vectorized envs and large minibatches, for throughput, and a
# learning rate annealed to 0 so that the end of a short run is stable. The README's first command uses it:
#
#   sb3-sequel train --env InvertedPendulum-v5 --method sequel --conf-file hyperparams/ppo_fast.yml
#   sb3-sequel train --env Hopper-v5 --method sequel --conf-file hyperparams/ppo_fast.yml     # the next step
#
# Why not RL Zoo's tuned Hopper settings (hyperparams/ppo.yml)? At 1e5-3e5 steps they collapse on the *true*
# reward too (quick tier, Hopper-v5 `true` seed 1: final return 6 over 3,717 one-second episodes; a 3e5-step run with
# 8 envs and log_std_init=-2 fell from ~1,000 to ~80 and back): a single env with 512-step rollouts, a small initial
# action noise (log_std_init -2) and a constant learning rate. These settings are SB3's PPO defaults (64x64 tanh
# policy and value nets, log_std 0, gamma 0.99, GAE 0.95, clip 0.2, 10 epochs) with 8 envs x 256 steps (the same
# 2,048 steps per update), minibatch 256 instead of 64 (4x fewer gradient steps; ~2,800 steps/s here against ~900
# for RL Zoo's Hopper settings) and lin_3e-4. Measured for true-reward PPO and SEQUEL on seeds 0-2 by the `first`
# tier (benchmarks/suite.py, benchmarks/first_run.py). The preference settings are those of hyperparams/ppo.yml
# with a session every 10k steps, for every method alike.

x-preference: &preference
  augmentation: sequel
  teacher: oracle
  selection: disagreement
  segment_length: 50
  feedback_freq: 10000         # counts the steps of all 8 envs together; 1,000 labels by 2e5 steps
  queries_per_session: 50
  mu: 4
  lambda_u: 1.0
  delta: 0.025
  eval_queries: 1000
  reward_profile: auto         # the reward ensemble: 3 x 3x64, batch 64 on a CPU; SURF's 3x256, 128 on a GPU (ppo.yml)

x-ppo-fast: &ppo-fast
  normalize: true
  n_envs: 8
  policy: 'MlpPolicy'
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: lin_3e-4
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  vf_coef: 0.5

Hopper-v5:
  <<: *ppo-fast
  n_timesteps: !!float 3e5
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

# HalfCheetah and Walker2d: SB3's defaults with 8 envs learn far less per step than RL Zoo's tuned settings there
# (1e6 steps, true reward, seed 0, mean return over 500k-1M: HalfCheetah 1,356 against 5,164, Walker2d 2,023 against
# 3,997; benchmarks/results/validate/). So these two use RL Zoo's tuned settings (hyperparams/ppo.yml); HalfCheetah's
# with the rollout split over 8 envs x 64 steps (the same 512 steps per update), the same minibatches and epochs, so the
# same gradient steps per env step; only collecting the rollout gets cheaper (batched policy calls). RL Zoo's settings
# spend most of their time in those gradient steps (20 epochs of minibatches of 64), which is why the gain is small.
x-zoo-policy: &zoo-policy
  policy_kwargs: "dict(
                    log_std_init=-2,
                    ortho_init=False,
                    activation_fn=nn.ReLU,
                    net_arch=dict(pi=[256, 256], vf=[256, 256])
                  )"

HalfCheetah-v5:                # RL Zoo HalfCheetah-v4 (tuned), 8 envs x 64 steps instead of 1 x 512
  <<: *zoo-policy
  normalize: true
  n_envs: 8
  policy: 'MlpPolicy'
  n_timesteps: !!float 3e5
  batch_size: 64
  n_steps: 64
  gamma: 0.98
  learning_rate: !!float 2.0633e-05
  ent_coef: 0.000401762
  clip_range: 0.1
  n_epochs: 20
  gae_lambda: 0.92
  max_grad_norm: 0.8
  vf_coef: 0.58096
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

# Walker2d: RL Zoo's own settings, 1 env x 512 steps. Split over several envs they learned less per step on every seed
# run (1e6 steps, true reward, mean return over 500k-1M; RL Zoo's: 3,997 and 3,091 on seeds 0 and 1): 8 envs x 64 reached
# 2,579 and 2,520, 4 envs x 128 3,709 and 2,520, for 1.3x and 1.2x the steps per second; not worth what they lose.
Walker2d-v5:                   # RL Zoo Walker2d-v4 (tuned, no policy_kwargs), unchanged
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_timesteps: !!float 3e5
  batch_size: 32
  n_steps: 512
  gamma: 0.99
  learning_rate: !!float 5.05041e-05
  ent_coef: 0.000585045
  clip_range: 0.1
  n_epochs: 20
  gae_lambda: 0.95
  max_grad_norm: 1
  vf_coef: 0.871923
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

# The README's first command: balancing is learned within ~50k steps on the true reward, and the episode ends when
# the pole falls, so what the scripted teacher prefers (staying up) has to be learned through the absorbing state.
InvertedPendulum-v5:
  <<: *ppo-fast
  n_timesteps: !!float 1.5e5
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 500

# The full tier (benchmarks/suite.py --tier full) runs every locomotion task from this file. Swimmer and Reacher keep
# RL Zoo's tuned settings (hyperparams/ppo.yml): they were not part of the throughput comparison, and Swimmer's
# already runs 4 envs with 1,024-step rollouts and 256-sample minibatches.
Swimmer-v5:                    # RL Zoo Swimmer-v4 (tuned)
  normalize: true
  n_envs: 4
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  gamma: 0.9999
  n_steps: 1024
  batch_size: 256
  learning_rate: !!float 6e-4
  gae_lambda: 0.98
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

Reacher-v5:                    # RL Zoo Reacher-v2 (tuned)
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  batch_size: 32
  n_steps: 512
  gamma: 0.9
  learning_rate: 0.000104019
  ent_coef: 7.52585e-08
  clip_range: 0.3
  n_epochs: 5
  gae_lambda: 1.0
  max_grad_norm: 0.9
  vf_coef: 0.950368
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        segment_length: 25     # an episode is 50 steps; SURF's crop stores 25 + 2*5 = 35
        max_feedback: 500

# ---------------------------------------------------------------------------------------------- Meta-World
# The paper's four Meta-World tasks, with PPO as the paper runs them (MetaWorld-<task> ids are registered by
# sb3_sequel.zoo: Meta-World/MT1 with env_name=<task>, 500 steps an episode, no termination). The fast settings'
# 8 envs x 256 steps and minibatches of 256, with the 256x256 policy and value nets of hyperparams/ppo.yml's
# Meta-World entries (which reached 52% success on reach-v3 in 1e5 steps with 1 env x 1024). The success flag of an
# episode's last step goes to monitor.csv. The preference schedule is the paper's (a session every 20k steps);
# the budget follows what PEBBLE and SURF give Meta-World (10k-20k labels with SAC), halved for these machines:
# 100 queries a session, 5,000 labels over the first 50 sessions (the whole 1e6-step run).
MetaWorld-door-close-v3: &metaworld
  <<: *ppo-fast
  n_timesteps: !!float 1e6
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], vf=[256, 256]))"
  monitor_kwargs: "dict(info_keywords=('success',))"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        feedback_freq: 20000
        queries_per_session: 100
        max_feedback: 5000

MetaWorld-drawer-close-v3:
  <<: *metaworld

MetaWorld-window-close-v3:
  <<: *metaworld

MetaWorld-reach-v3:
  <<: *metaworld

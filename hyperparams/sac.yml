# SAC settings for the SEQUEL paper's environments, in RL Zoo's format (see ppo.yml for the conventions).
#
#   python -m rl_zoo3.train --algo sac --env Hopper-v5 --conf-file hyperparams/sac.yml --gym-packages sb3_sequel.zoo
#   sb3-sequel train --algo sac --env Hopper-v5 --method sequel
#
# The replay buffer stores the learned reward of the step it was collected with; after each feedback session the
# callback relabels the whole buffer with the new reward model (relabel_buffer, as PEBBLE does).
# Where the numbers come from:
# - SAC: RL Zoo's v4 MuJoCo settings (rl_zoo3 2.9.2 hyperparams/sac.yml: SB3 defaults + learning_starts 10000);
#   Meta-World after PEBBLE/SURF's SAC (3x256 networks, batch 512, initial temperature 0.1, 1,000 random steps
#   first, then 9,000 steps of unsupervised state-entropy pre-training: PEBBLE); FetchReach after
#   RL Zoo's FetchReach-v1 without HER (see there).
# - Preference loop and budgets: as ppo.yml (paper, SURF/B-Pref, Christiano et al.).

x-preference: &preference
  augmentation: sequel         # THE method switch: sequel | surf | none
  teacher: oracle
  selection: disagreement
  segment_length: 50
  feedback_freq: 20000         # the paper's PPO schedule, kept for comparable budgets over time
  queries_per_session: 50
  mu: 4
  lambda_u: 1.0
  delta: 0.025
  eval_queries: 1000
  reward_profile: auto          # the reward ensemble: 3 x 3x64, batch 64 on a CPU; SURF's 3x256, 128 on a GPU (ppo.yml)
  relabel_buffer: true

x-mujoco: &mujoco              # RL Zoo HalfCheetah-v4 & co. for SAC
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

Hopper-v5:
  <<: *mujoco

Walker2d-v5:
  <<: *mujoco

HalfCheetah-v5:
  <<: *mujoco

Swimmer-v5:                    # RL Zoo Swimmer-v4: gamma 0.999
  <<: *mujoco
  gamma: 0.999
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 500

Reacher-v5:                    # not in RL Zoo for SAC: the MuJoCo defaults; 50-step episodes
  <<: *mujoco
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        segment_length: 25
        max_feedback: 500

MetaWorld-door-close-v3: &metaworld
  n_timesteps: !!float 1e6
  monitor_kwargs: "dict(info_keywords=('success',))"
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  gamma: 0.99
  tau: 0.005
  ent_coef: 'auto_0.1'
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[256, 256, 256])"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 10000    # PEBBLE/SURF: 10k-20k on Meta-World
        queries_per_session: 200
        pretrain_steps: 9000   # PEBBLE's unsupervised state-entropy phase (B-Pref/SURF scripts: num_unsup_steps=9000)
        pretrain_k: 5          # PEBBLE: k = 5

MetaWorld-drawer-close-v3:
  <<: *metaworld

MetaWorld-window-close-v3:
  <<: *metaworld

MetaWorld-reach-v3:
  <<: *metaworld

# RL Zoo's FetchReach-v1 settings WITHOUT HerReplayBuffer: HER relabels goals and recomputes rewards with the
# env's compute_reward, i.e. with the true reward, which would bypass the learned one. Hence 1e5 steps (HER: 2e4).
# Needs `--gym-packages sb3_sequel.zoo gymnasium_robotics`.
FetchReach-v4:
  n_timesteps: !!float 1e5
  policy: 'MultiInputPolicy'
  buffer_size: 1000000
  ent_coef: 'auto'
  batch_size: 256
  gamma: 0.95
  learning_rate: 0.001
  learning_starts: 1000
  normalize: true
  policy_kwargs: "dict(net_arch=[64, 64])"
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        segment_length: 25
        feedback_freq: 5000
        queries_per_session: 25
        max_feedback: 500

SocialNav-v0:                  # SB3 SAC defaults; 5e5 steps and 30% uniform queries as in ppo.yml
  n_timesteps: !!float 5e5
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  policy: 'MlpPolicy'
  learning_starts: 1000
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        uniform_fraction: 0.3
        queries_per_session: 25
        max_feedback: 500

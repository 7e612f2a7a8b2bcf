# TD3 settings (RL Zoo format) for the MuJoCo tasks and SocialNav; see ppo.yml for the conventions and the
# preference settings' sources. TD3: RL Zoo's v4 MuJoCo settings (rl_zoo3 2.9.2 hyperparams/td3.yml).
#
#   sb3-sequel train --algo td3 --env HalfCheetah-v5 --method sequel

x-preference: &preference
  augmentation: sequel         # THE method switch: sequel | surf | none
  teacher: oracle
  selection: disagreement
  segment_length: 50
  feedback_freq: 20000
  queries_per_session: 50
  mu: 4
  lambda_u: 1.0
  delta: 0.025
  eval_queries: 1000
  reward_profile: auto          # the reward ensemble: 3 x 3x64, batch 64 on a CPU; SURF's 3x256, 128 on a GPU (ppo.yml)
  relabel_buffer: true
  max_feedback: 1000

x-mujoco: &mujoco              # RL Zoo HalfCheetah-v4 & co. for TD3
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  noise_type: 'normal'
  noise_std: 0.1
  train_freq: 1
  gradient_steps: 1
  learning_rate: !!float 1e-3
  batch_size: 256
  policy_kwargs: "dict(net_arch=[400, 300])"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference

Hopper-v5:
  <<: *mujoco

Walker2d-v5:
  <<: *mujoco

HalfCheetah-v5:
  <<: *mujoco

Swimmer-v5:                    # RL Zoo Swimmer-v4: gamma 0.9999
  <<: *mujoco
  gamma: 0.9999
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 500

Reacher-v5:                    # 50-step episodes
  <<: *mujoco
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        segment_length: 25
        max_feedback: 500

SocialNav-v0:
  <<: *mujoco
  n_timesteps: !!float 5e5
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  learning_starts: 1000
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        uniform_fraction: 0.3
        queries_per_session: 25
        max_feedback: 500

# PPO settings for the SEQUEL paper's environments, in RL Zoo's format.
#
#   python -m rl_zoo3.train --algo ppo --env Hopper-v5 --conf-file hyperparams/ppo.yml --gym-packages sb3_sequel.zoo
#   sb3-sequel train --env Hopper-v5 --method sequel        # the same run, in one command
#
# The method is ONE value: `augmentation` in `x-preference` below (sequel | surf | none = plain preference
# learning after Christiano et al.); `sb3-sequel train --method` or
# `--hyperparams preference:"dict(augmentation='surf')"` override it per run (with --gym-packages sb3_sequel.zoo).
# For the true-reward reference run, drop `vec_env_wrapper` and `callback` (`sb3-sequel train --method true`).
#
# Where the numbers come from:
# - PPO: RL Zoo's tuned v4 settings (rl_zoo3 2.9.2 hyperparams/ppo.yml); v5 has none of its own and
#   the v5 tasks have the same dynamics and observations. Untuned tasks use SB3's PPO defaults, said so below.
# - Preference loop: the paper (feedback session every 20k timesteps, τ/δ/λ/μ, disagreement selection, 1,000
#   accuracy queries per session); segment length 50 and the 3 x 3x256 ensemble from SURF/B-Pref (their public code).
# - Budgets (max_feedback): ~700 labels for MuJoCo in Christiano et al. 2017 and ~1,400 for B-Pref's PrefPPO, so
#   1,000 for the locomotion tasks; 10,000 for Meta-World (PEBBLE/SURF: 10k-20k); 500 for the easier or shorter
#   tasks. With 50 queries a session the locomotion budget is spent after 20 sessions (~400k steps), when the
#   policy changes most; Meta-World asks 200 a session to spend 10k over 1M steps.
# Keys starting with "x-" are shared blocks, not environments.

x-preference: &preference
  augmentation: sequel         # THE method switch: sequel | surf | none
  teacher: oracle              # B-Pref teacher: oracle | mistake | noisy | skip | myopic | equal
  selection: disagreement      # paper: ensemble disagreement
  segment_length: 50           # SURF/B-Pref
  feedback_freq: 20000         # paper: a session every 20k timesteps
  queries_per_session: 50      # M of Algorithm 1 (callback default)
  mu: 4                        # paper, SURF and SEQUEL
  lambda_u: 1.0                # paper, SURF and SEQUEL
  delta: 0.025                 # paper (SEQUEL only)
  # tau is left to the method: 0.9 for SEQUEL, 0.99 for SURF (paper); set it here to force one value.
  eval_queries: 1000           # paper, Fig. 3
  # The reward ensemble follows the device (the callback's default): on a CPU 3 members x 3 hidden layers of 64,
  # batch 64, <= 50 gradient steps a session; on a GPU SURF's 3 x 3x256, batch 128, <= 100 steps (a 3x256 step takes
  # ~0.5 s on a CPU core, ~5x that with mu = 4). `reward_profile: surf` or `cpu` picks one anywhere.
  reward_profile: auto

x-mujoco-policy: &mujoco-policy
  policy_kwargs: "dict(
                    log_std_init=-2,
                    ortho_init=False,
                    activation_fn=nn.ReLU,
                    net_arch=dict(pi=[256, 256], vf=[256, 256])
                  )"

# SB3 PPO defaults (n_steps 2048 → 1024 to get one update per ~2 Meta-World episodes), for tasks RL Zoo never tuned.
x-ppo-untuned: &ppo-untuned
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_steps: 1024
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  clip_range: 0.2
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], vf=[256, 256]))"

# ---------------------------------------------------------------------------------------------------- MuJoCo
Hopper-v5:                     # RL Zoo Hopper-v4 (tuned)
  <<: *mujoco-policy
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  batch_size: 32
  n_steps: 512
  gamma: 0.999
  learning_rate: !!float 9.80828e-05
  ent_coef: 0.00229519
  clip_range: 0.2
  n_epochs: 5
  gae_lambda: 0.99
  max_grad_norm: 0.7
  vf_coef: 0.835671
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 1000

Walker2d-v5:                   # RL Zoo Walker2d-v4 (tuned; RL Zoo gives it no policy_kwargs)
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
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

HalfCheetah-v5:                # RL Zoo HalfCheetah-v4 (tuned)
  <<: *mujoco-policy
  normalize: true
  n_envs: 1
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e6
  batch_size: 64
  n_steps: 512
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

Swimmer-v5:                    # RL Zoo Swimmer-v4 (tuned)
  normalize: true
  n_envs: 4                    # feedback_freq counts the steps of all 4 envs together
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
        max_feedback: 500      # forward speed is an easy reward to infer

# The paper's Reacher is DeepMind Control's; that needs an older dm-control than mujoco 3.3 allows (metaworld pins mujoco 3.3.0),
# so gymnasium's Reacher-v5 (50-step episodes) stands in.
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
# MetaWorld-<task> ids are registered by sb3_sequel.zoo (Meta-World/MT1 with env_name=<task>, 500 steps).
MetaWorld-door-close-v3: &metaworld
  <<: *ppo-untuned
  n_timesteps: !!float 1e6
  monitor_kwargs: "dict(info_keywords=('success',))"  # success at the episode's last step, in monitor.csv
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        max_feedback: 10000    # PEBBLE/SURF use 10k-20k on Meta-World
        queries_per_session: 200  # 50 sessions over 1M steps spend the budget

MetaWorld-drawer-close-v3:
  <<: *metaworld

MetaWorld-window-close-v3:
  <<: *metaworld

MetaWorld-reach-v3:
  <<: *metaworld

# -------------------------------------------------------------------------------------- Gymnasium-Robotics
# Needs `--gym-packages sb3_sequel.zoo gymnasium_robotics` (sb3-sequel train adds it). Dict observations: the
# wrapper flattens them for the reward model, the policy takes them as they are.
FetchReach-v4:
  <<: *ppo-untuned
  policy: 'MultiInputPolicy'
  n_timesteps: !!float 2e5
  n_steps: 512
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        segment_length: 25     # an episode is 50 steps
        feedback_freq: 5000    # short task: 40 sessions in 200k steps
        queries_per_session: 25
        max_feedback: 500

# -------------------------------------------------------------------------------------------------- ours
# SocialNav-v0 (sb3_sequel.envs, 250 steps). 5e5 steps as the paper's pre-training on the default reward; the 30%
# uniformly drawn queries are the paper's human-study setting, kept here so scripted runs match it.
SocialNav-v0:
  <<: *ppo-untuned
  n_timesteps: !!float 5e5
  n_steps: 1024
  monitor_kwargs: "dict(info_keywords=('is_success',))"  # reached the end of the corridor
  vec_env_wrapper: sb3_sequel.PreferenceRewardWrapper
  callback:
    - sb3_sequel.PreferenceCallback:
        <<: *preference
        uniform_fraction: 0.3
        queries_per_session: 25
        max_feedback: 500

# SEMDICE: reward-free pre-training, in rl_zoo3's format.
#   semdice-zoo train --algo semdice --env urlb/walker-pretrain-v0
# SEMDICE never reads the reward: `--eval-freq` and `-optimize` measure the state entropy of the policy.

# URLB, state-based: one configuration for walker, quadruped and jaco. Its estimator and actor settings are SEMDICE's
# class defaults (ent_coef auto, a fixed actor std of 1.0 via actor_std "auto", knn_standardize, k = 6, one Q
# head, alpha 0.5, soft chi^2), chosen on tuning seeds 100-105 by scripts/tune_semdice.py and the head count
# comparison (docs/benchmarks/defaults.rst). Only the budget differs from the class defaults, and on purpose: it is the paper's GPU budget (2 M steps,
# batch 1024, lr 1e-4, one update every 2 env steps, 5 000 random warm-up steps), where the tuning ran at CPU scale
# (batch 256, lr 3e-4). The authors' fixed std of 0.2 scored lowest of every tuning arm on every domain.
urlb/walker-pretrain-v0: &urlb-pretrain
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-4
  buffer_size: 1000000
  learning_starts: 5000
  batch_size: 1024
  train_freq: 2
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[256, 256], state_net_arch=[256, 256])"

urlb/quadruped-pretrain-v0:
  <<: *urlb-pretrain

urlb/jaco-pretrain-v0:
  <<: *urlb-pretrain

# Laptop-sized runs (a few minutes on a CPU); the actor shape matches sac.yml / td3.yml,
# so `--pretrained` fine-tuning applies.
Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  train_freq: 2
  gradient_steps: 1
  alpha: 0.5
  f_divergence: 'soft_chisq'
  policy_kwargs: "dict(net_arch=[64, 64], state_net_arch=[64, 64])"

MountainCarContinuous-v0:
  n_timesteps: 50000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  train_freq: 2
  gradient_steps: 1
  alpha: 0.5
  f_divergence: 'soft_chisq'
  policy_kwargs: "dict(net_arch=[64, 64], state_net_arch=[64, 64])"

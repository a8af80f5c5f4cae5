# TD3 on the URLB downstream tasks, in rl_zoo3's format: from scratch, or fine-tuned from SEMDICE with
#   semdice-zoo train --algo td3 --env urlb/walker-walk-v0 --pretrained logs/semdice/urlb-walker-pretrain-v0_1/urlb-walker-pretrain-v0.zip
# or python -m sb3_semdice.finetune --algo td3 ..., which reads this file too (not policy / policy_kwargs: the
# architecture is the pre-trained model's). Both warm-start the model by default; --no-warm-start for the plain hand-off.

# URLB's fine-tuning protocol (Laskin et al., 2021), as the SEMDICE authors' code runs it: 100 k steps,
# lr 1e-4, batch 1024, 4 000 random warm-up steps, one update every 2 env steps, target tau 0.01, exploration noise std 0.2.
# The actor is SEMDICE's (hyperparams/semdice.yml): net_arch [256, 256], ReLU, so the hand-off applies.
urlb/walker-stand-v0: &urlb-finetune
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-4
  buffer_size: 100000
  learning_starts: 4000
  batch_size: 1024
  gamma: 0.99
  tau: 0.01
  train_freq: 2
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.2
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"

urlb/walker-walk-v0:
  <<: *urlb-finetune

urlb/walker-run-v0:
  <<: *urlb-finetune

urlb/walker-flip-v0:
  <<: *urlb-finetune

urlb/quadruped-stand-v0:
  <<: *urlb-finetune

urlb/quadruped-walk-v0:
  <<: *urlb-finetune

urlb/quadruped-run-v0:
  <<: *urlb-finetune

urlb/quadruped-jump-v0:
  <<: *urlb-finetune

urlb/jaco-reach_top_left-v0:
  <<: *urlb-finetune

urlb/jaco-reach_top_right-v0:
  <<: *urlb-finetune

urlb/jaco-reach_bottom_left-v0:
  <<: *urlb-finetune

urlb/jaco-reach_bottom_right-v0:
  <<: *urlb-finetune

# Laptop-sized: the actor shape of semdice.yml's Pendulum-v1 / MountainCarContinuous-v0 entries.
Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  gamma: 0.98
  learning_starts: 1000
  noise_type: 'normal'
  noise_std: 0.1
  learning_rate: !!float 1e-3
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.ReLU)"

MountainCarContinuous-v0:
  n_timesteps: 300000
  policy: 'MlpPolicy'
  noise_type: 'ornstein-uhlenbeck'
  noise_std: 0.5
  learning_rate: !!float 1e-3
  batch_size: 256
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.ReLU)"

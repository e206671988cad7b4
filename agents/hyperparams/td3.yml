# RL Zoo hyperparameter file (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html) for
# DCMotorPID-v0: `dcmotor train-sb3 --algo td3` reads it (not shipped), and so does
#   python -m rl_zoo3.train --algo td3 --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/td3.yml
# Episodes are 150 steps (1.5 s); rewards are potential-based and small (a return of
# log(1 + J0) - log(1 + J)), so gamma = 0.99 sees the whole episode.
DCMotorPID-v0:
  n_envs: 1
  n_timesteps: 50000
  policy: MlpPolicy
  learning_starts: 1500
  buffer_size: 200000
  batch_size: 256
  learning_rate: !!float 3e-4
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1

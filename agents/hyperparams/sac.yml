# RL Zoo hyperparameter file (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html) for
# DCMotorPID-v0: `dcmotor train-sb3 --algo sac` reads it (the shipped SAC was made with these), and so does
#   python -m rl_zoo3.train --algo sac --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/sac.yml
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

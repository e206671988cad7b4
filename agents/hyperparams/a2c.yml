# RL Zoo hyperparameter file for DCMotorPID-v0: `dcmotor train-sb3 --algo a2c` reads it (not shipped), and
#   python -m rl_zoo3.train --algo a2c --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/a2c.yml
DCMotorPID-v0:
  n_envs: 4
  n_timesteps: 600000
  policy: MlpPolicy
  n_steps: 150
  learning_rate: !!float 7e-4
  gamma: 0.99

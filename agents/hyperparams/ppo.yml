# RL Zoo hyperparameter file (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html) for
# DCMotorPID-v0: `dcmotor train-sb3 --algo ppo` reads it, and so does
#   python -m rl_zoo3.train --algo ppo --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/ppo.yml
# The shipped PPO (agents/checkpoints/ppo) was trained with these on the residual action map
# (action 0 = the documented fixed PID): `dcmotor train-sb3 ... --env-kwargs action_map:residual
# "action_decades:[1,1,1]" reward_j_scale:0.001`, or for RL Zoo (which evaluates the values)
# `--env-kwargs "action_map:'residual'" "action_decades:[1,1,1]" reward_j_scale:0.001`.
# 64 motors in one batched VecEnv; one rollout = 150 steps (one 1.5 s episode) x 64 motors; small
# initial exploration noise (std 0.14 in action units: gains within about 35 % of the policy's mean).
DCMotorPID-v0:
  n_envs: 64
  n_timesteps: !!float 12e6
  policy: MlpPolicy
  n_steps: 150
  batch_size: 2400
  n_epochs: 10
  learning_rate: !!float 1e-4
  gamma: 0.99
  policy_kwargs:
    log_std_init: -2

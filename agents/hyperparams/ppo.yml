# RL Zoo hyperparameter file (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html) for
# DCMotorPID-v0: `dcmotor train-sb3 --algo ppo` reads it, and so does
#   python -m rl_zoo3.train --algo ppo --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/ppo.yml
# The shipped PPO (agents/checkpoints/ppo) was trained with these, as a residual around the shipped gain
# table on the residual action map: `dcmotor train-sb3 --algo ppo --residual-base gain-table
# --env-kwargs action_map:residual "action_decades:[1,1,1]" reward_j_scale:0.001` (RL Zoo steps plain
# envs, so it has no residual base: there the action 0 is the documented fixed PID, with
# `--env-kwargs "action_map:'residual'" "action_decades:[1,1,1]" reward_j_scale:0.001`).
# 256 motors in one batched VecEnv; one rollout = 150 steps (one 1.5 s episode) x 256 motors, 4 minibatches.
# Exploration noise is small (std 0.018 in action units: gains within about 4 % of the policy's mean)
# because the action is the PID's gains every 0.01 s: a noisy integral gain scales the whole integral
# term, so the speed ripples and eq. 21's last-sample error grows; with std 0.14 (log_std_init -2) the
# early training episodes scored 25x worse (geometric mean J 5.4) than the same policy's deterministic
# actions (0.214, the gain table).
DCMotorPID-v0:
  n_envs: 256
  n_timesteps: !!float 8e6
  policy: MlpPolicy
  n_steps: 150
  batch_size: 9600
  n_epochs: 5
  learning_rate: !!float 1e-4
  gamma: 0.99
  policy_kwargs:
    log_std_init: -4

# RL Zoo hyperparameter file for DCMotorPID-v0 with `preset: realistic`: the settings the shipped
# realistic PPO (agents/checkpoints/realistic/ppo) was trained with, which differ from ppo.yml (made for
# the paper preset's PPO later): `dcmotor train-sb3 --algo ppo --preset realistic --conf-file
# agents/hyperparams/ppo-realistic.yml --eval-freq 500000 --env-kwargs action_map:residual
# "action_decades:[1,1,1]" reward_j_scale:0.001`; for RL Zoo add `--env-kwargs "preset:'realistic'"`.
# 64 motors in one batched VecEnv; one rollout = 150 steps x 64 motors; initial exploration std 0.14.
DCMotorPID-v0:
  n_envs: 64
  n_timesteps: !!float 6e6
  policy: MlpPolicy
  n_steps: 150
  batch_size: 2400
  n_epochs: 10
  learning_rate: !!float 1e-4
  gamma: 0.99
  policy_kwargs:
    log_std_init: -2

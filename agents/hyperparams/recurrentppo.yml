# RL Zoo hyperparameter file for DCMotorPID-v0: `dcmotor train-sb3 --algo recurrentppo` reads it, and so does
#   python -m rl_zoo3.train --algo ppo_lstm --env DCMotorPID-v0 --gym-packages dcmotor_env \
#       --conf-file agents/hyperparams/recurrentppo.yml
# RecurrentPPO (sb3-contrib): an LSTM policy trained by RL, the counterpart of the paper's supervised LSTM.
# Train on the residual action map (action 0 = the documented fixed PID):
#   --env-kwargs action_map:residual "action_decades:[1,1,1]"
DCMotorPID-v0:
  n_envs: 64
  n_timesteps: 3000000
  policy: MlpLstmPolicy
  n_steps: 150
  batch_size: 2400
  n_epochs: 10
  learning_rate: !!float 1e-4
  gamma: 0.99
  policy_kwargs:
    log_std_init: -2

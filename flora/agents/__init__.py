"""Online RL parts: SAC, its replay buffer, PEBBLE's state-entropy reward, the numpy eval policy.

Plain torch/numpy; no ray, mlflow or optuna (the core runs in one process). The online trial that uses them
is flora.online.
"""

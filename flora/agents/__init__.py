"""Online RL parts (issue #6): SAC, its replay buffer, PEBBLE's state-entropy reward, the numpy eval policy.

Plain torch/numpy; no ray, mlflow or optuna (style rule 1). The online trial that uses them is flora.online.
"""

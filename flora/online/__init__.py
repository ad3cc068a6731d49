"""The online tier: SAC + PEBBLE + FLoRA's Algorithm 1 as a trial (trial.py), its checkpoints,
ψ0 pretraining with PEBBLE (pretrain.py) and the `flora train` command (cli.py).
"""

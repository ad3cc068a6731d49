"""Reward learning: the ψ0 ensemble, its checkpoints, adapters (what trains), schemes (how labels are used)
and the :class:`RewardLearner` that composes them (docs/paper-to-code.md).

Import submodules directly (``from flora.rewards.learner import RewardLearner``); this package file stays
empty of imports so that ``import flora.rewards.nets`` does not pull in the rest.
"""

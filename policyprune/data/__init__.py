"""Demonstration data: replay-buffer loading, sequence sampling, normalisation.

Family- and task-agnostic: a zarr store in Diffusion Policy's ``ReplayBuffer`` layout, windows
with its edge padding, and a min-max normaliser to [-1, 1] that is saved with the model.

Example:
    >>> from policyprune.data import ReplayBuffer, SequenceSampler, MinMaxNormalizer

    Sketch, not run as a doctest (it needs a dataset on disk)::

        buf = ReplayBuffer.load("pusht_expert_train.zarr", keys=["state", "keypoint", "action"])
        windows = SequenceSampler.for_policy(buf, horizon=16, n_obs_steps=2, n_action_steps=8)
"""

from .replay_buffer import MinMaxNormalizer, ReplayBuffer, SequenceSampler, episode_split

__all__ = ["MinMaxNormalizer", "ReplayBuffer", "SequenceSampler", "episode_split"]

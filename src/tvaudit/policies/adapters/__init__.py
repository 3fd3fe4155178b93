"""Adapters that put external VLA families behind the tvaudit Policy interface.

oft: MergeVLA / OpenVLA-OFT checkpoint dirs (HF model with remote code, action
head and proprio projector .pt files, dataset_statistics.json).
lerobot: LeRobot pi05 / SmolVLA dirs; needs lerobot (Python >= 3.12) and is
imported by nothing else in tvaudit.
"""

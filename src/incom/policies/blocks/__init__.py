"""Baseline building blocks (DP, ACT, WB-VIMA), kept apart from the paper's modules in ``incom.model``.

Nothing here imports ``incom.policies``' registry, so a block can be imported on its own without a cycle.
"""

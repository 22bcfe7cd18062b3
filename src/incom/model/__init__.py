"""The paper's modules, one file each (Figure 2's boxes), and its Table-3 swaps ``qformer``, ``dense_head``.

Baseline-only parts (DDPM, 1D UNet, ResNet, PointNet) live in ``incom.policies.blocks``.
"""

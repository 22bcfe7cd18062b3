"""DSPv2 baseline: point cloud + DINOv2 fused by a Q-Former, single (deep) scale, dense one-shot action head.

Built from InCoM's own parts (the paper swaps exactly these in its Table 3 ablations), so encoders match.
"""

from __future__ import annotations

from incom.policies.base import register_policy
from incom.policies.incom import InComPolicy

# intent_token: DSPv2 reads the action history through h_t in c (InCoM's tiny preset keeps h_t out of it).
DSPV2 = {"fusion": "qformer", "scale_weights": "single_scale", "decoder": "dense", "intent_token": True}


@register_policy("dspv2")
class DSPv2Policy(InComPolicy):
    @classmethod
    def preset_config(cls, preset: str):
        from incom.config import replace

        return replace(super().preset_config(preset), **DSPV2)

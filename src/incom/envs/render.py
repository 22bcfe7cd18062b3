"""The one Vulkan check: SAPIEN renders (even on CPU, via Mesa's lavapipe) only with a supported device."""

from __future__ import annotations

import functools

VULKAN_HELP = ("no Vulkan device: install Mesa >= 25 lavapipe "
               "(Debian 12: apt-get install -t bookworm-backports mesa-vulkan-drivers), see scripts/setup.sh")


@functools.cache
def require_vulkan() -> str:
    """Return SAPIEN's device summary, or raise ``RuntimeError(VULKAN_HELP)`` if no usable device exists.

    A device must report ``Supported: 1``: Debian 12's stock Mesa 22 lavapipe is listed but lacks
    ``descriptorBindingPartiallyBound``, which SAPIEN needs.
    """
    import sapien.render

    try:
        summary = sapien.render.get_device_summary()
    except RuntimeError as e:
        raise RuntimeError(f"{VULKAN_HELP} (SAPIEN: {e})") from None
    if "Supported: 1" not in summary:
        raise RuntimeError(f"{VULKAN_HELP} (SAPIEN found only unsupported devices: {summary.strip()!r})")
    return summary

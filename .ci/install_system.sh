#!/usr/bin/env bash
# System packages incom needs: a Vulkan device for SAPIEN. On CPU that is Mesa >= 25 lavapipe
# (Debian 12 ships 22.3, which lacks descriptorBindingPartiallyBound -> take it from bookworm-backports).
set -euo pipefail
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
if [ ! -f /etc/debian_version ]; then
  echo "install_system.sh: not Debian; install Mesa >= 25 (lavapipe) Vulkan drivers yourself" >&2; exit 0
fi
major=$(cut -d. -f1 /etc/debian_version)
export DEBIAN_FRONTEND=noninteractive
if [ "$major" = "12" ]; then
  echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/incom-backports.list >/dev/null
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libdrm2 >/dev/null
  $SUDO apt-get install -y -qq libvulkan1 vulkan-tools >/dev/null
else
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 vulkan-tools >/dev/null
fi
vulkaninfo --summary 2>/dev/null | grep -E "deviceName|driverInfo" | head -4 || true

#!/usr/bin/env bash
# One set-up path for newcomers and CI: system Vulkan (for the simulator), a venv, incom with torch pinned.
set -euo pipefail
cd "$(dirname "$0")/.."
bash .ci/install_system.sh
[ -x .venv/bin/python ] || python3.11 -m venv .venv
.venv/bin/pip install -q -U pip
# torch is pinned first and again in every install so nothing can pull a (multi-GB) CUDA build.
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q torch==2.13.0 -e ".[dev]"

"""InCoM: intent-driven perception and structured coordination for mobile manipulation."""

import os

# OpenMP threads that spin while waiting steal the core a neighbour process needs (incom.threads); libgomp reads
# this once, when torch loads it, so it is set before anything here imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

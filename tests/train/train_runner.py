"""``python tests/train/train_runner.py train ...``: the incom CLI with the test fakes (for subprocesses)."""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import train_fakes

from incom.cli import main

if __name__ == "__main__":
    torch.set_num_threads(1)
    train_fakes.install()
    sys.exit(main(sys.argv[1:]))

import sys
from pathlib import Path

# The fake policy/env/dataset live with the trainer tests; both suites share them.
sys.path.insert(0, str(Path(__file__).parents[1] / "train"))

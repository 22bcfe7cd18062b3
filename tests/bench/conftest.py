import sys
from pathlib import Path

# The fake policy and demo reader live with the trainer tests; --data is tried on them.
sys.path.insert(0, str(Path(__file__).parents[1] / "train"))

"""Importing ``incom.envs`` silences ManiSkill's 'not installed with git' line and keeps its real warnings."""

import subprocess
import sys

# get_commit_info() is what every RecordEpisode calls; a pip-installed mani_skill logs the line there
SCRIPT = """
import sys
import mani_skill
from mani_skill.utils.logging_utils import logger
mani_skill.get_commit_info()
print("-- incom.envs --", file=sys.stderr, flush=True)
import incom.envs
mani_skill.get_commit_info()
logger.warning("a real warning")
"""


def test_not_installed_with_git_is_silenced_and_real_warnings_show():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], check=False, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stderr
    before, after = proc.stderr.split("-- incom.envs --")
    assert "not installed with git" in before, proc.stderr  # the line exists here: the check below means it
    assert "not installed with git" not in after, proc.stderr
    assert "a real warning" in after, proc.stderr

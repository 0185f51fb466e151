"""benchmarks/environment.py: what the benchmarks rely on to run on a machine without git history."""
import os
import subprocess

import benchmark_scripts


def test_commit_available_tells_readable_commits_from_missing_ones():
    """HEAD of this checkout is readable, a well-formed hash that names no object is not (the
    earlier-code cases of spme_levers.py are then skipped instead of failing)."""
    environment = benchmark_scripts.load("environment")
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                          cwd=os.path.dirname(__file__)).stdout.strip()
    assert environment.commit_available(head)
    assert not environment.commit_available("0" * 40)

"""The commits of the code that trained a run: one line per start or resume in its folder.

``<run>/commits.txt`` holds ``<time> <commit>`` lines (``<commit>-dirty`` when tracked files
had uncommitted changes, ``unknown`` outside a git checkout). A run resumed by other code shows
two different commits, and its exported evidence says so.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> _ = record_commit(d, commit="0f2a333")
    >>> run_commits(d)
    ['0f2a333']
"""

from __future__ import annotations

import functools
import os
import subprocess
import time

__all__ = ["COMMITS_FILE", "code_commit", "record_commit", "run_commits"]

#: the file of a run directory that lists the commits that trained it
COMMITS_FILE = "commits.txt"


@functools.lru_cache(maxsize=None)
def code_commit(repo: str) -> str:
    """The commit checked out at ``repo`` (read once per process: the code it runs)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def record_commit(run_dir: str, repo: str | None = None, commit: str | None = None) -> str:
    """Appends the commit of ``repo`` (or ``commit``) to the run's :data:`COMMITS_FILE`;
    returns it."""
    if commit is None:
        commit = code_commit(os.path.abspath(repo or os.getcwd()))
    os.makedirs(run_dir, exist_ok=True)  # the run's first line may come before its other files
    with open(os.path.join(run_dir, COMMITS_FILE), "a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {commit}\n")
    return commit


def run_commits(run_dir: str) -> list[str]:
    """The distinct commits that started or resumed the run, in order."""
    try:
        with open(os.path.join(run_dir, COMMITS_FILE)) as f:
            words = f.read().split()
    except OSError:
        return []
    return list(dict.fromkeys(words[1::2]))

"""The versions that produced a number: written beside every benchmark, run and checkpoint."""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path

# The CUDA plugins say which toolkit a GPU number ran on (None on a CPU-only install).
PACKAGES = (
    "ppt", "jax", "jaxlib", "jax-cuda12-plugin", "jax-cuda13-plugin", "mujoco", "mujoco-mjx", "flax", "optax",
    "orbax-checkpoint", "numpy",
)  # fmt: skip


def git_commit(root: Path | None = None) -> str | None:
    """The commit of the checkout at ``root`` (default: ppt's own), with '+dirty' if it has
    changes, or None outside git.

    A snapshot of a commit (``tools/snapshot.sh``, for a machine whose copy of the repository is
    not this one) names its commit in a ``SOURCE_COMMIT`` file, which wins over any git around it.
    """
    root = Path(__file__).resolve().parent.parent if root is None else root
    stamp = root / "SOURCE_COMMIT"
    if stamp.is_file():
        return stamp.read_text().strip() or None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("+dirty" if dirty else "")


def versions(extra: tuple[str, ...] = ()) -> dict[str, str | None]:
    """Python, the commit and the installed version of ``PACKAGES`` and ``extra`` (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version(), "commit": git_commit()}
    for name in (*PACKAGES, *extra):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out

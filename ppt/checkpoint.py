"""Saving and loading pytrees with orbax, with clear errors for missing or mismatched files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp


def save(path: str | Path, tree: Any) -> Path:
    """Write ``tree`` to the directory ``path`` (absolute or not); refuses to overwrite."""
    path = Path(path).resolve()
    if path.exists():
        raise FileExistsError(f"checkpoint {path} exists; choose a new path")
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(path, tree)
    return path


def load(path: str | Path, like: Any) -> Any:
    """Read the pytree at ``path`` into the structure, shapes and dtypes of ``like``."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            return checkpointer.restore(path, abstract)
    except Exception as err:  # orbax raises several types for corrupt or mismatched files
        raise ValueError(f"checkpoint {path} is corrupt or does not match the expected structure: {err}") from err

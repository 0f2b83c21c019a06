"""Saving and loading pytrees with orbax, with one-line errors for missing, mismatched or corrupt files.

A load compares the checkpoint's metadata (names, shapes, dtypes) with the expected tree before it
reads any array: a mismatch is then named leaf by leaf, and orbax never starts the reads that, when
one fails, leave its other reads to die noisily with the event loop.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

Arrays = dict[str, tuple[tuple[int, ...], str]]  # leaf name -> (shape, dtype)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read into the expected tree; the message is one line."""


class MismatchError(CheckpointError):
    """A readable checkpoint of another structure; ``stored`` lists its arrays."""

    def __init__(self, message: str, stored: Arrays):
        super().__init__(message)
        self.stored = stored


def _stored(tree: Any) -> Any:
    """``tree`` without its zero-size leaves (None there), which orbax cannot write; their shape
    and dtype alone say what they hold, and ``load`` takes them from its ``like``."""
    return jax.tree.map(lambda x: x if np.size(x) else None, tree)


def save(path: str | Path, tree: Any) -> Path:
    """Write ``tree`` to the directory ``path`` (absolute or not); refuses to overwrite."""
    path = Path(path).resolve()
    if path.exists():
        raise FileExistsError(f"checkpoint {path} exists; choose a new path")
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(path, _stored(tree))
    return path


def stored_arrays(path: str | Path) -> Arrays:
    """The arrays a checkpoint holds, from its metadata alone."""
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            tree = checkpointer.metadata(Path(path).resolve()).item_metadata.tree
    except Exception as err:  # orbax raises several types for unreadable metadata
        raise CheckpointError(f"checkpoint {path} is corrupt: its metadata cannot be read") from err
    return {leaf.name: (tuple(leaf.shape), str(np.dtype(leaf.dtype))) for leaf in jax.tree.leaves(tree)}


def expected_arrays(like: Any) -> Arrays:
    """The non-empty arrays of ``like`` under the names orbax stores them by."""
    flat, _ = jax.tree_util.tree_flatten_with_path(like)
    return {
        ".".join(map(str, ocp.tree.str_keypath(path))): (tuple(np.shape(x)), str(np.dtype(x.dtype)))
        for path, x in flat
        if np.size(x)
    }


def differences(stored: Arrays, like: Any) -> list[str]:
    """How the stored arrays differ from ``like``'s, one phrase per leaf; empty if they match."""
    expected = expected_arrays(like)
    out = [f"{n} is missing" for n in expected if n not in stored]
    out += [f"{n} is not expected" for n in stored if n not in expected]
    out += [
        f"{n} is {stored[n][0]} {stored[n][1]}, expected {want[0]} {want[1]}"
        for n, want in expected.items()
        if n in stored and stored[n] != want
    ]
    return out


def load(path: str | Path, like: Any) -> Any:
    """Read the pytree at ``path`` into the structure, shapes and dtypes of ``like``."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    stored = stored_arrays(path)
    found = differences(stored, like)
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise MismatchError(f"checkpoint {path} does not match the expected structure: {found[0]}{more}", stored)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _stored(like))
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            restored = iter(jax.tree.leaves(checkpointer.restore(path, abstract)))
    except Exception as err:  # orbax raises several types for corrupt files
        raise CheckpointError(f"checkpoint {path} is corrupt: its arrays cannot be read") from err
    leaves, treedef = jax.tree.flatten(like)
    return treedef.unflatten([next(restored) if np.size(x) else x for x in leaves])

"""Saving and loading pytrees with orbax, with one-line errors for missing, mismatched or corrupt files.

A load compares the checkpoint's metadata (names, shapes, dtypes) with the expected tree before it
reads any array: a mismatch is then named leaf by leaf, and orbax never starts the reads that, when
one fails, leave its other reads to die noisily with the event loop.

Orbax writes and reads from threads of its own. Ctrl-C in the middle of a save used to raise
KeyboardInterrupt in the main thread alone: the save's threads then died at exit with 80 to 300
lines of tracebacks (``cannot schedule new futures after interpreter shutdown``) and left a
``*.orbax-checkpoint-tmp`` folder. Every save and load therefore runs ``uninterrupted``: a Ctrl-C
that comes during one takes effect as soon as it has finished.
"""

from __future__ import annotations

import contextlib
import re
import signal
import threading
from collections.abc import Iterator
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


TEMPORARY = ".orbax-checkpoint-tmp"  # orbax writes into ``<path>.orbax-checkpoint-tmp[-...]``, then renames it
_holding = threading.local()


@contextlib.contextmanager
def uninterrupted() -> Iterator[None]:
    """Hold back SIGINT (Ctrl-C) until the block ends, then deliver it to the handler it would have
    met (Python's: KeyboardInterrupt, raised where the block ends). Outside the main thread, or
    where SIGINT is ignored or left to the operating system, nothing changes; nested blocks deliver
    at the outermost one's end."""
    if threading.current_thread() is not threading.main_thread() or getattr(_holding, "on", False):
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):  # SIG_IGN (a background job) or SIG_DFL: nothing to hold back
        yield
        return
    held: list[tuple[int, Any]] = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append((signum, frame)))
    _holding.on = True
    try:
        yield
    finally:
        _holding.on = False
        signal.signal(signal.SIGINT, previous)
        if held:  # even where the block failed: the user asked to stop
            previous(*held[0])


def unfinished(folder: str | Path) -> list[Path]:
    """The folders of saves into ``folder`` that were cut off (SIGKILL, a crash) before orbax renamed them."""
    return sorted(p for p in Path(folder).glob(f"*{TEMPORARY}*") if p.is_dir())


def _stored(tree: Any) -> Any:
    """``tree`` without its zero-size leaves (None there), which orbax cannot write; their shape
    and dtype alone say what they hold, and ``load`` takes them from its ``like``."""
    return jax.tree.map(lambda x: x if np.size(x) else None, tree)


def save(path: str | Path, tree: Any) -> Path:
    """Write ``tree`` to the directory ``path`` (absolute or not); refuses to overwrite. A Ctrl-C
    meanwhile stops the program once the checkpoint is whole (``uninterrupted``)."""
    path = Path(path).resolve()
    if path.exists():
        raise FileExistsError(f"checkpoint {path} exists; choose a new path")
    with uninterrupted(), ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(path, _stored(tree))
    return path


def stored_arrays(path: str | Path) -> Arrays:
    """The arrays a checkpoint holds, from its metadata alone."""
    try:
        with uninterrupted(), ocp.StandardCheckpointer() as checkpointer:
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
        with uninterrupted(), ocp.StandardCheckpointer() as checkpointer:
            restored = iter(jax.tree.leaves(checkpointer.restore(path, abstract)))
    except Exception as err:  # orbax raises several types for corrupt files
        raise CheckpointError(f"checkpoint {path} is corrupt: its arrays cannot be read") from err
    leaves, treedef = jax.tree.flatten(like)
    return treedef.unflatten([next(restored) if np.size(x) else x for x in leaves])


CHECKPOINT = re.compile(r"^step_(\d+)$")


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of a run folder's finished checkpoints, oldest first (orbax's temporary folders skipped)."""
    folder = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*") if (m := CHECKPOINT.match(p.name))]
    return sorted(found)

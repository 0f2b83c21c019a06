"""Training configuration for the programs: presets, typed command-line overrides and JSON.

The settings themselves are ``ppt.learn.config.TrainConfig`` (the learner's frozen dataclass tree,
validated as it is built). Presets are complete configs; ``override`` applies ``key=value``
strings with dotted keys (``sac.learning_rate=1e-3``), parsing each value by the field's type and
rebuilding the dataclasses, so every validation runs before anything compiles. Configs round-trip
through JSON (``to_dict``/``from_dict``), which is how a run folder records and resumes them; a
key that moved into a group (``MOVED``) is refused by its old name on the command line, and read
under its new one from a recorded config (``upgrade_config``).
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import json
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ppt.learn.config import ConfigError, TrainConfig


def _tiny() -> dict:
    return {
        "designs": 3, "envs": 4, "episodes": 8, "gradient_steps": 2, "learning_starts": 8, "log_every": 2,
        "vae_update_every": 4, "evaluation": {"designs": 2, "episodes": 4, "every": 1}, "checkpoints": {"every": 1},
        "sac": {"batch_size": 8, "hidden": (16, 16)}, "vae": {"hidden": 8, "latent": 4},
        "flight": {"max_time": 1.0, "record_points": 8},
    }  # fmt: skip


# The paper's temperature starts at 1 and its learning rate is 3e-4: on rewards of a few metres the
# entropy bonus then outweighs the miss for tens of thousands of updates. Runs with few, batched
# steps start cooler and learn faster.
QUICK_SAC = {"initial_temperature": 0.1, "learning_rate": 1e-3}

# The parameter-range search (experiments/range_search.py): about a third of the report's designs
# cannot get near most targets, and no single parameter separates them, so the paper preset keeps
# the designs that a fine grid of launches (ppt.oracle.FILTER_GRID) can bring within 0.3 m (median).
REACHABLE = {"design_filter": 0.3}

# The default learner, both settings (docs/method.md): the VAE's latents of the previous throws and
# an estimate of the design read from the same throws; an estimator practised on a bank of random
# throws of planes of its own; hindsight targets; launches in the target's frame; critics of the
# miss vector, a quarter of every batch the bank's random launches; and at decision time the
# launch refined on the critics, corrected by the plane's previous throws, on a state whose plane
# is first fitted to them.
LEARNER = {
    "identity": "vae+estimate", "designs": 1000, "relabel": 0.9, "action_frame": "target", "critic": "miss",
    "bank_share": 0.25, "planner": {"refine_steps": 10, "residual_width": 0.25, "fit_steps": 3, "fit_prior": 10.0},
    "estimator": {
        "designs": 4096, "throws": 10, "histories": 256, "updates": 8, "pretrain": 3000,
    },
}  # fmt: skip

# The paper's stack: the VAE's latents alone, the critics of Q, the world's frame, no planning.
PAPER_LEARNER = {
    "identity": "vae", "designs": 10, "relabel": 0.0, "action_frame": "world", "critic": "reward",
    "bank_share": 0.0, "planner": {"refine_steps": 0, "residual_width": 0.0, "fit_steps": 0},
}  # fmt: skip

PRESETS: dict[str, dict] = {
    # stable-baselines3's defaults and the paper's sizes: one plane per step, one gradient step per throw.
    "paper": {
        "envs": 1, "episodes": 15000, "gradient_steps": 1, "learning_starts": 100, "vae_update_every": 6,
        "log_every": 300, "evaluation": {"every": 5}, "checkpoints": {"every": 5}, **REACHABLE, **PAPER_LEARNER,
    },
    # A GPU throws hundreds of planes at once; many gradient steps per step keep the agent learning.
    "fast": {
        "envs": 256, "episodes": 5120, "gradient_steps": 256, "learning_starts": 1024, "vae_update_every": 256,
        "log_every": 6, "evaluation": {"every": 5}, "checkpoints": {"every": 5}, **LEARNER, "sac": QUICK_SAC,
    },
    # The embedded default without a GPU, within 10 minutes on two cores: fewer throws, gradient
    # steps and practice planes than a GPU's.
    "cpu": {
        "episodes": 1536, "gradient_steps": 32, "evaluation": {"every": 6}, **LEARNER, "sac": QUICK_SAC,
        "estimator": {**LEARNER["estimator"], "designs": 512, "pretrain": 1000},
    },
    # For tests: tiny networks, short flights, seconds to compile; the paper's learner.
    "tiny": _tiny(),
}  # fmt: skip

# One-step episodes are single throws: more of them.
ONESTEP = {
    "fast": {"episodes": 30720},
    "cpu": {"episodes": 9216},
}


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _convert(tp: Any, value: Any, key: str) -> Any:
    """A JSON/CLI value as field type ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} is a group of settings; set its fields as {key}.<name>=<value>")
        return _build(tp, value, key)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(arg, value, key)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(" or ".join(errors))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key} must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a tuple such as (1, 2), got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{key} must have {len(args)} entries, got {value!r}")
        return tuple(_convert(a, v, key) for a, v in zip(args, value))
    if origin in (Mapping, dict) or tp is Mapping:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a mapping, got {value!r}")
        return {k: _convert(args[1], v, f"{key}.{k}") if args else v for k, v in value.items()}
    raise ConfigError(f"{key} has a type ({tp}) that cannot be set")


def _build(cls: type, values: Mapping, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        raise _unknown(f"{prefix}.{unknown[0]}" if prefix else unknown[0])
    kwargs = {k: _convert(hints[k], v, f"{prefix}.{k}" if prefix else k) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{prefix or 'config'}: {err}") from err


def to_dict(config: Any) -> dict:
    """JSON-ready nested dict (tuples become lists)."""

    def plain(x):
        if dataclasses.is_dataclass(x):
            return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, Mapping):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [plain(v) for v in x]
        if isinstance(x, np.generic):
            return x.item()
        return x

    return plain(config)


def from_dict(values: Mapping) -> TrainConfig:
    return _build(TrainConfig, values)


def _missing(cls: type, values: Mapping, prefix: str = "") -> list[str]:
    """The dotted keys of ``cls``'s fields (a dataclass's fields' too) that ``values`` lacks."""
    hints, out = typing.get_type_hints(cls), []
    for field in (f for f in dataclasses.fields(cls) if f.init):
        key = f"{prefix}{field.name}"
        if field.name not in values:
            out.append(key)
        elif _is_dataclass_type(hints[field.name]) and isinstance(values[field.name], Mapping):
            out += _missing(hints[field.name], values[field.name], f"{key}.")
    return out


def read_config(path: str | Path) -> TrainConfig:
    """A run folder's ``config.json``: the whole config it recorded (``to_dict``; one recorded before
    keys moved into groups, ``upgrade_config``, reads as today's), or a one-line
    ``ConfigError`` naming the file where it cannot be read, is not JSON (a write cut off), lacks
    settings (defaults would stand in for the run's own) or holds a value the config refuses."""
    path = Path(path)
    try:
        values = json.loads(path.read_text())
    except OSError as err:
        raise ConfigError(f"{path} cannot be read: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not text, so not a run's config") from None
    except json.JSONDecodeError as err:
        raise ConfigError(
            f"{path} is not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}): cut off or edited?"
        ) from None
    if not isinstance(values, Mapping):
        raise ConfigError(f"{path} holds a JSON {type(values).__name__}, not a run's config (an object of settings)")
    values = upgrade_config(values)
    missing = _missing(TrainConfig, values)
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ConfigError(
            f"{path} lacks the settings {', '.join(missing[:3])}{more}: a run writes them all, so this is not "
            "a run's config (or one of another version of ppt)"
        )
    try:
        return from_dict(values)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def config_keys(config: Any = None) -> dict[str, Any]:
    """Every settable dotted key of a config (default: ``TrainConfig()``) and its value."""

    def flat(values: Mapping, prefix: str) -> dict[str, Any]:
        out = {}
        for k, v in values.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {f"{prefix}{k}": v})
        return out

    return flat(to_dict(TrainConfig() if config is None else config), "")


# Keys that left the config (docs/notebook/removed-options.md), and where each went.
REMOVED = {
    "physics": "every run flies the plane model of docs/physics.md; experiments/glide_polar.py takes physics overrides",
    "flight.engine": "MJX's step is a check of ppt's (ppt.sim.throw.throw's engine, tests/sim/test_throw.py)",
    "flight.unroll": "a benchmark's setting (experiments/bench_sim.py --unroll, ppt.sim.throw.throw's unroll)",
    "sac.target_entropy": "it is -|A|, stable-baselines3's: -6, -9 and 0 gained nothing",
    "sac.critics": "there are two (clipped double Q): five were no better",
    "estimator.source": "the estimator practises on its bank (estimator.throws, estimator.designs): the replay lost",
    "estimator.points": "a throw's digest reads 16 points (ppt.learn.estimator.POINTS)",
    "vae.features": "the VAE reads the simulator's 10 numbers per point, or vae.parts of them",
    "vae.heads": "the VAE's attention has 2 heads (ppt.learn.vae.HEADS)",
    "ranges.scale": "set the intervals themselves (ranges.wing_tip_z, ranges.winglet_z, ranges.intervals)",
    "design_draw": "an episode's plane is one of the store's designs at random: a fresh one every episode did no better",
    "filter_grid": "the design filter searches a grid of 14 x 19 x 13 launches (ppt.oracle.FILTER_GRID)",
    "estimator.hidden": "the estimator's networks are 128 x 128 wide (ppt.learn.estimator.HIDDEN)",
    "estimator.learning_rate": "the estimator's Adam rate is 1e-3 (ppt.learn.estimator.LEARNING_RATE): 1e-4 lost",
    "design_seed": "every run trains on the planes of seed 0 (ppt.host.run_keys); runs differ by seed",
    "checkpoints.keep": "a run folder keeps its latest 3 checkpoints (ppt.train.KEEP_CHECKPOINTS)",
    "keep_checkpoints": "a run folder keeps its latest 3 checkpoints (ppt.train.KEEP_CHECKPOINTS)",
}

# Keys that moved into a group of the settings one part of the programs reads
# (docs/notebook/removed-options.md), and their names now.
MOVED = {
    "eval_every": "evaluation.every", "eval_designs": "evaluation.designs", "eval_seed": "evaluation.seed",
    "eval_episodes": "evaluation.episodes", "refine_steps": "planner.refine_steps",
    "residual_width": "planner.residual_width", "fit_steps": "planner.fit_steps", "fit_prior": "planner.fit_prior",
    "checkpoint_every": "checkpoints.every", "checkpoint_seconds": "checkpoints.seconds",
}  # fmt: skip


def upgrade_config(values: Mapping) -> dict:
    """A config dict (``to_dict``'s shape) with each key of ``MOVED`` under its name now, so that the
    configs which run folders and results JSONs recorded before the keys moved read as today's."""
    out = dict(values)
    for old, new in MOVED.items():
        if old in out:
            group, name = new.split(".")
            out[group] = {**out.get(group, {}), name: out.pop(old)}
    return out


def _unknown(key: str) -> ConfigError:
    """An unknown key's error: its name now where it moved (``MOVED``), where a removed key went
    (``REMOVED``), or the keys it may have meant (same last part, or close spelling)."""
    if key in MOVED:
        return ConfigError(f"config key {key!r} moved: it is now {MOVED[key]}")
    parts = key.split(".")
    for prefix in (".".join(parts[:i]) for i in range(len(parts), 0, -1)):
        if prefix in REMOVED:
            return ConfigError(f"config key {key!r} was removed: {REMOVED[prefix]}")
    keys = list(config_keys())
    leaf = key.rsplit(".", 1)[-1]
    close = [k for k in keys if k.rsplit(".", 1)[-1] == leaf and k != key]
    close += [k for k in difflib.get_close_matches(key, keys, n=3, cutoff=0.75) if k not in close]
    hint = f"; did you mean {' or '.join(close[:3])}?" if close else "; python -m ppt.train --help lists the keys"
    return ConfigError(f"unknown config key {key!r}{hint}")


def _merge(base: dict, update: Mapping) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _parse_value(text: str) -> Any:
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare string, such as a path or a setting name


def override(config: TrainConfig, assignments: list[str]) -> TrainConfig:
    """``config`` with ``key=value`` assignments applied (dotted keys for nested settings)."""
    values = to_dict(config)
    for assignment in assignments:
        if "=" not in assignment:
            raise ConfigError(f"override {assignment!r} must look like key=value")
        key, text = assignment.split("=", 1)
        node, parts = values, key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), Mapping):
                raise _unknown(key.strip())
            node = node[part]
        if parts[-1] not in node:
            raise _unknown(key.strip())
        value = _parse_value(text)
        if isinstance(node[parts[-1]], str) and not isinstance(value, str):
            value = text.strip()  # a string setting takes the text as written: identity=none is "none"
        node[parts[-1]] = value
    return from_dict(values)


def preset(name: str, setting: str = "multistep") -> TrainConfig:
    """A named preset for one setting."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    values = _merge({"setting": setting}, PRESETS[name])
    if setting == "onestep":
        values = _merge(values, ONESTEP.get(name, {}))
    return from_dict(values)


def default_preset() -> str:
    """``fast`` where JAX sees a GPU, ``cpu`` otherwise."""
    return "fast" if jax.default_backend() == "gpu" else "cpu"


def configure(preset_name: str, setting: str, overrides: list[str]) -> TrainConfig:
    """A preset (``auto``: ``default_preset()``) with overrides applied, its per-setting sizes those
    of the setting the overrides end on (``setting=onestep`` counts as much as ``--setting``)."""
    for assignment in overrides:
        key, _, text = assignment.partition("=")
        if key.strip() == "setting":
            setting = _parse_value(text)
    return override(preset(default_preset() if preset_name == "auto" else preset_name, setting), overrides)


OVERRIDE = re.compile(r"^[A-Za-z_][\w.]*=")


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """(options, key=value overrides) of a command line, so overrides may come anywhere, even
    after an option that takes several values (``--seeds 11 12 history=5``)."""
    return [a for a in argv if not OVERRIDE.match(a)], [a for a in argv if OVERRIDE.match(a)]


def keys_help() -> str:
    """The config keys and their defaults, for ``--help``."""
    return "config keys (key=value; defaults before a preset's changes):\n" + "\n".join(
        f"  {k} = {v}" for k, v in config_keys().items()
    )

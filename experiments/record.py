"""The record of trained seeds evaluated on sets of unseen planes: the one JSON shape that
``results.py`` writes for a run and ``tuning.py`` (and ``ablations.py`` through it) for each
variant, so that one reader serves them all; and ``upgrade``, which reads the shapes they wrote
before into it, so the JSONs under ``docs/`` keep building their tables.

A record (``record``; every miss in metres, every per-throw list one value per throw):

- ``seeds``: the training seeds; ``search``: the best-launch search its sets ran ("none": none);
- ``sets``: per unseen-plane set, the policy's launches as configured (``scores``, with the set's
  ``eval_seed``, and the best launch's misses beside the agent's where searched);
- ``evaluations``: the same agents' launches under other planners, by name (``evaluations_of``):
  ``{"changes": {...}, "sets": [...]}``, the changes to the planner's fields (``planned``), each
  set as in ``sets``;
- ``train``: the training planes in the run's last periodic evaluation (``scores``);
- ``train_seconds``, ``seconds``, ``config``, ``versions``, ``device`` (``device_of``).

A set's ``eval_seed`` is the ``evaluation.seed`` its unseen planes were drawn with; a config
recorded before keys moved into groups reads as today's (``ppt.config.upgrade_config``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ppt.config import upgrade_config
from ppt.learn.config import ConfigError, TrainConfig

REACH = 0.1  # metres: a target the best launch comes this close to counts as reachable


class Scored(NamedTuple):
    """One evaluation of stacked seeds' agents: the misses (seeds, E, T) and, for a state that
    estimates the plane, the estimate's squared errors from the same flights (seeds, E, T)."""

    miss: np.ndarray
    estimate_error: np.ndarray | None = None


class SetScores(NamedTuple):
    """One unseen-plane set: the policy's launches, the same agents' under each named evaluation,
    and the best launch's misses (E, T) where searched."""

    policy: Scored
    evaluations: dict[str, Scored]
    best: np.ndarray | None = None


def evaluations_of(refine_steps: int = 0, residual_width: float = 0.0, fit_steps: int = 0, fit_prior: float = 1.0):
    """The evaluations of the same agents beside the policy's launches, by name, each the planner's
    fields it changes (``planned``): ``refined`` (``planner.refine_steps``, ``critic=miss``), with
    ``residual_width`` also ``refined_residual`` (corrected by each episode's previous throws,
    ``planner.residual_width``), with ``fit_steps`` also ``fitted`` (the refined and corrected
    launches of states whose plane was fitted to those throws, ``planner.fit_steps``); the last
    is the most complete. A correction or fit without refinement is a ConfigError."""
    if (residual_width or fit_steps) and not refine_steps:
        raise ConfigError("--residual-width and --fit-steps evaluate refined launches: they need --refine-steps")
    if not refine_steps:
        return {}
    evaluations = {"refined": {"refine_steps": refine_steps}}
    if residual_width:
        evaluations["refined_residual"] = {"refine_steps": refine_steps, "residual_width": residual_width}
    if fit_steps:
        evaluations["fitted"] = {
            "refine_steps": refine_steps, "residual_width": residual_width, "fit_steps": fit_steps, "fit_prior": fit_prior
        }  # fmt: skip
    return evaluations


def planned(config: TrainConfig, changes: dict) -> TrainConfig:
    """``config`` under one evaluation's ``changes`` (``evaluations_of``): they name the planner's
    fields, which a record wrote as the config's own keys before the planner was a group."""
    return dataclasses.replace(config, planner=dataclasses.replace(config.planner, **changes))


def reach_split(miss: np.ndarray, best: np.ndarray, reach: float = REACH) -> dict:
    """Per throw, the agent's misses (seeds, E, T) and the best launch's (E, T) on the episodes
    whose best launch comes within ``reach`` metres (the targets its plane can be seen to reach)
    and on the rest: an agent that misses targets no launch reaches is told apart from one that
    misses reachable ones. A split with no episode is None."""
    reachable = best <= reach  # (E, T)

    def mean_where(x, where):  # (..., E, T), (E, T) -> (T,), None where no episode
        where = np.broadcast_to(where, x.shape).reshape(-1, x.shape[-1])
        total, count = np.sum(x.reshape(where.shape) * where, axis=0), np.sum(where, axis=0)
        return [float(t / c) if c else None for t, c in zip(total, count)]

    return {
        "reachable_share": reachable.mean(axis=0).tolist(),
        "agent_mean_miss_reachable": mean_where(miss, reachable),
        "best_launch_mean_miss_reachable": mean_where(best, reachable),
        "agent_mean_miss_unreachable": mean_where(miss, ~reachable),
        "best_launch_mean_miss_unreachable": mean_where(best, ~reachable),
    }


def scores(scored: Scored, best: np.ndarray | None = None) -> dict:
    """Per throw: the agents' mean miss pooled over seeds and episodes, each seed's (seeds, T), the
    spread and the share within ``REACH``, the estimate's error where there is one, and beside them
    the best launch's where searched (``reach_split`` too)."""
    miss = np.asarray(scored.miss)
    out = {
        "agent_mean_miss": miss.mean(axis=(0, 1)).tolist(),
        "agent_seed_means": miss.mean(axis=1).tolist(),
        "agent_std": miss.reshape(-1, miss.shape[-1]).std(axis=0).tolist(),
        f"agent_within_{REACH}": (miss <= REACH).mean(axis=(0, 1)).tolist(),
    }
    if scored.estimate_error is not None:
        out["estimate_error"] = np.asarray(scored.estimate_error).mean(axis=(0, 1)).tolist()
    if best is None:
        return out
    best = np.asarray(best)
    return {
        **out,
        "best_launch_mean_miss": best.mean(axis=0).tolist(),
        f"best_launch_within_{REACH}": (best <= REACH).mean(axis=0).tolist(),
        **reach_split(miss, best),
    }


def device_of(devices) -> dict:
    """The devices a run's seeds were sharded over (``jax.Device`` objects): their platform, kind and names."""
    devices = list(devices)
    return {"platform": devices[0].platform, "kind": devices[0].device_kind, "devices": [str(d) for d in devices]}


def record(
    seeds: list[int],
    sets: dict[int, SetScores],
    train: Scored,
    *,
    changes: dict[str, dict],
    search: str,
    config: dict,
    versions: dict,
    device: dict,
    train_seconds: float,
    seconds: float,
) -> dict:
    """The record of the module's docstring from the training ``seeds``, each unseen set's scores
    by ``eval_seed`` (in the order run), the training planes' scores and, for each evaluation that
    ``SetScores.evaluations`` names, the config ``changes`` it made (``evaluations_of``)."""

    def unseen(pick) -> list[dict]:
        return [{"eval_seed": e, **scores(pick(s), s.best)} for e, s in sets.items()]

    return {
        "seeds": list(seeds),
        "search": search,
        "sets": unseen(lambda s: s.policy),
        "evaluations": {
            name: {"changes": made, "sets": unseen(lambda s, name=name: s.evaluations[name])}
            for name, made in changes.items()
        },
        "train": scores(train),
        "train_seconds": train_seconds,
        "seconds": seconds,
        "config": config,
        "versions": versions,
        "device": device,
    }


def headline(rec: dict) -> list[dict]:
    """The sets a results row scores: those of the most complete evaluation where the run made any
    (the last of ``evaluations``), else the policy's own launches."""
    return list(rec["evaluations"].values())[-1]["sets"] if rec["evaluations"] else rec["sets"]


def last_throw(sets: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """The last throw's mean miss per set (sets,) and per set and training seed (sets, seeds): the
    throw with the full history, which the studies compare."""
    means = np.array([s["agent_mean_miss"][-1] for s in sets], dtype=float)
    return means, np.array([[m[-1] for m in s["agent_seed_means"]] for s in sets], dtype=float)


def seed_means(sets: list[dict]) -> np.ndarray:
    """(seeds,) each training seed's last-throw miss, averaged over the sets."""
    return last_throw(sets)[1].mean(axis=0)


# A tuning variant before the record: the unseen sets' lists, per set (the last throw but in per_throw_unseen).
_OLD_SETS = ("unseen_mean_miss", "unseen_seed_means", "per_throw_unseen", f"unseen_within_{REACH}")


def _last_of(value, throws: int) -> list:
    """A per-throw list of which the old shape kept only the last throw's ``value``: None before it."""
    return [None] * (throws - 1) + [value]


def _old_sets(old: dict, eval_seeds: list[int], errors: list | None = None) -> list[dict]:
    """Record sets from a tuning variant's (or its evaluation's) unseen lists: every throw of the
    pooled mean, the last throw alone of each seed's mean and of the share within ``REACH``."""
    throws, out = len(old["per_throw_unseen"][0]), []
    for i, e in enumerate(eval_seeds):
        s = {"eval_seed": e, "agent_mean_miss": old["per_throw_unseen"][i],
             "agent_seed_means": [_last_of(m, throws) for m in old["unseen_seed_means"][i]]}  # fmt: skip
        if f"unseen_within_{REACH}" in old:
            s[f"agent_within_{REACH}"] = _last_of(old[f"unseen_within_{REACH}"][i], throws)
        if errors is not None:
            s["estimate_error"] = errors[i]
        out.append(s)
    return out


def _old_variant(old: dict, file: dict) -> dict:
    """A tuning or ablations variant as tuning.py wrote it before the record, in the record's shape;
    the file's versions and device (ablations.py's) become the variant's."""
    eval_seeds, throws = file["eval_seeds"], len(old["per_throw_unseen"][0])
    train = {
        "agent_mean_miss": _last_of(old["train_mean_miss"], throws),
        "agent_seed_means": [_last_of(m, throws) for m in old["train_seed_means"]],
    }
    if "estimate_error_train" in old:
        train["estimate_error"] = old["estimate_error_train"]
    named = {k: v for k, v in old.items() if isinstance(v, dict) and "per_throw_unseen" in v}
    return {
        "overrides": old["overrides"],
        "seeds": file["seeds"],
        "search": "none",
        "sets": _old_sets(old, eval_seeds, old.get("estimate_error_unseen")),
        "evaluations": {
            name: {"changes": {k: v for k, v in e.items() if k not in _OLD_SETS}, "sets": _old_sets(e, eval_seeds)}
            for name, e in named.items()
        },
        "train": train,
        "train_seconds": old["train_seconds"],
        "seconds": old["seconds"],
        "config": old["config"],
        "versions": file.get("versions"),
        "device": file.get("device"),
    }


def _old_results(old: dict) -> dict:
    """A results.py JSON as written before the record: its ``sets`` scored the most complete
    evaluation (``evaluation``, its changes), the policy's launches beside them in ``mode_sets``
    where that was not the policy's own; its ``devices`` named the devices alone; no training planes."""
    rest = {k: v for k, v in old.items() if k not in ("sets", "mode_sets", "evaluation", "devices")}
    changes = old.get("evaluation") or {}
    evaluations = {}
    if changes:
        name = list(evaluations_of(**changes))[-1]
        evaluations = {name: {"changes": changes, "sets": old["sets"]}}
    return {
        **rest,
        "sets": old["mode_sets"] if changes else old["sets"],
        "evaluations": evaluations,
        "train": None,
        "device": {"devices": old["devices"]},
    }


def _grouped(rec: dict) -> dict:
    """A record with its config in today's shape (``ppt.config.upgrade_config``); a JSON without a
    config (no run's record: ``experiments/notebook/paired.py``'s, say) as it is."""
    return {**rec, "config": upgrade_config(rec["config"])} if "config" in rec else rec


def upgrade(data: dict) -> dict:
    """A results, tuning or ablations JSON in the record's shape, whichever shape wrote it: a file
    of variants has each old variant (its ``unseen_seed_means``) read by ``_old_variant``, and a
    results file without ``evaluations`` by ``_old_results``; every record's config is read into
    today's groups (``_grouped``); a record of today comes back as it is."""
    if "variants" in data:
        variants = {n: _old_variant(v, data) if "unseen_seed_means" in v else v for n, v in data["variants"].items()}
        return {**data, "variants": {n: _grouped(v) for n, v in variants.items()}}
    if "sets" in data and "evaluations" not in data:
        return _grouped(_old_results(data))
    return _grouped(data)


def load(path: str | Path) -> dict:
    """A results, tuning or ablations JSON, in the record's shape (``upgrade``)."""
    return upgrade(json.loads(Path(path).read_text()))

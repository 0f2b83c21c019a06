"""How well previous throws tell a plane: the design estimator trained on simulated throws.

    python experiments/notebook/identification.py --setting onestep --pools 1000 8000 --eval-seeds 1 2 3 \
        estimator.throws=10 --json runs/identification.json [key=value ...]

For each pool size P, P designs are drawn from the config's ranges (``ppt.host.practice_fleet``:
a key of their own, apart from the training and unseen planes), each thrown ``estimator.throws``
times with uniform random actions (``ppt.host.bank_of_throws``), and the estimator of
``identity=estimate`` (``ppt.learn.estimator``, the config's ``estimator`` sizes) practises on
that bank as a training run's would (``ppt.learn.bank.estimator_practice``): every
Adam step takes ``--batch`` designs, n = ``history`` of their throws in a random order and the
first k held, k uniform in 0..n. It is then read on
histories it never saw: fresh throws of the unseen planes of each ``--eval-seeds`` and of the first
designs of its own pool. The JSON gives, per pool and per k, the squared error per parameter (in
half-widths) pooled over histories and parameters; k = 0 is the estimator's prior, about 1/3 for
parameters drawn uniformly. A pool that memorizes its designs gets its own planes right and the
unseen ones no better than the prior.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ppt.config import configure, override, split_overrides, to_dict
from ppt.host import bank_of_throws, practice_fleet, unseen_fleet
from ppt.learn import estimator
from ppt.learn.bank import estimator_practice
from ppt.learn.config import SETTINGS, ConfigError, TrainConfig
from ppt.report import write_json
from ppt.sim.model import Fleet
from ppt.versions import versions


def fit(reader, bank, rng, steps: int, config: TrainConfig):
    """The estimator after ``steps`` practice steps on ``bank`` (``ppt.learn.bank.estimator_practice``,
    ``estimator.histories`` histories each), in 20 jitted runs of steps; and their mean losses (20,)."""
    practise = jax.jit(functools.partial(estimator_practice, updates=max(1, steps // 20), config=config))
    losses = []
    for i in range(20):
        reader, loss = practise(reader, bank, rng=jax.random.fold_in(rng, i))
        losses.append(float(loss))
    return reader, np.asarray(losses)


def errors_by_held(reader, trajectory, mask, target, config: TrainConfig) -> np.ndarray:
    """(n + 1, P) the squared error of each parameter's estimate from the first k of each history's
    n throws (H, n, T, F), k = 0..n, against the parameters (H, P), pooled over the histories."""
    n = config.history
    out = []
    for k in range(n + 1):
        held = jnp.broadcast_to(jnp.arange(n)[None] < k, trajectory.shape[:2])
        guess = estimator.estimate(reader, trajectory, mask, held)
        out.append(np.asarray(jnp.mean((guess - target) ** 2, axis=0)))
    return np.stack(out)


def fresh_histories(fleet: Fleet, repeats: int, rng: jax.Array, config: TrainConfig):
    """``repeats`` histories of n new throws of every design of ``fleet``: (H, n, T, F), (H, n, T)
    and the designs' parameters (H, P)."""
    bank = bank_of_throws(fleet, repeats * config.history, rng, config)
    shape = (fleet.num_designs * repeats, config.history)
    return (
        bank.trajectory.reshape(*shape, *bank.trajectory.shape[2:]),
        bank.mask.reshape(*shape, -1),
        jnp.repeat(bank.target, repeats, axis=0),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="auto")
    parser.add_argument("--setting", choices=SETTINGS, default="onestep")
    parser.add_argument("--pools", type=int, nargs="+", default=[1000, 8000], help="designs the estimator learns from")
    parser.add_argument("--steps", type=int, default=4000, help="Adam steps per pool")
    parser.add_argument("--batch", type=int, default=256, help="histories per Adam step")
    parser.add_argument("--repeats", type=int, default=10, help="held-out histories per evaluated design")
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = parser.parse_args(options)
    try:
        config = configure(
            args.preset,
            args.setting,
            [*overrides, "identity=estimate", f"estimator.histories={args.batch}"],
        )
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    rng = jax.random.PRNGKey(args.seed)
    unseen = {s: unseen_fleet(override(config, [f"evaluation.seed={s}"])) for s in args.eval_seeds}
    tests = {s: fresh_histories(f, args.repeats, jax.random.fold_in(rng, 100 + s), config) for s, f in unseen.items()}
    rows = []
    for pool_size in args.pools:
        t0 = time.perf_counter()
        pool = practice_fleet(override(config, [f"estimator.designs={pool_size}"]))
        bank = bank_of_throws(pool, config.estimator.throws, jax.random.fold_in(rng, pool_size), config)
        simulate_s = time.perf_counter() - t0
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
        reader = estimator.init(
            jax.random.fold_in(rng, 1), flat(bank.trajectory), flat(bank.mask), bank.target.shape[-1]
        )
        t0 = time.perf_counter()
        reader, losses = fit(reader, bank, jax.random.fold_in(rng, 2), args.steps, config)
        fit_s = time.perf_counter() - t0
        own = pool.take(jnp.arange(min(pool_size, config.evaluation.designs)))
        own_tests = fresh_histories(own, args.repeats, jax.random.fold_in(rng, 7), config)
        unseen_errors = {s: errors_by_held(reader, *t, config) for s, t in tests.items()}  # (n + 1, P) each
        pooled = np.mean(list(unseen_errors.values()), axis=0)
        row = {
            "pool": pool_size,
            "final_loss": float(losses[-1]),
            "error_pool_fresh": errors_by_held(reader, *own_tests, config).mean(-1).tolist(),
            "error_unseen": {str(s): e.mean(-1).tolist() for s, e in unseen_errors.items()},
            "error_unseen_mean": pooled.mean(-1).tolist(),
            # per parameter, after the full history against none: 1 means the throws tell nothing of it
            "unseen_explained_per_parameter": (1 - pooled[-1] / pooled[0]).tolist(),
            "simulate_seconds": simulate_s,
            "fit_seconds": fit_s,
        }
        rows.append(row)
        print(
            f"pool {pool_size}: loss {row['final_loss']:.3f}; error by throws held, unseen "
            + " ".join(f"{e:.3f}" for e in row["error_unseen_mean"])
            + "; own designs, fresh throws "
            + " ".join(f"{e:.3f}" for e in row["error_pool_fresh"])
            + "; share of each parameter's variance told after n throws, unseen "
            + " ".join(f"{e:+.2f}" for e in row["unseen_explained_per_parameter"]),
            flush=True,
        )
        if args.json:
            write_json(args.json, {
                "command": " ".join(sys.argv), "args": vars(args), "config": to_dict(config), "rows": rows,
                "seconds": time.perf_counter() - started, "versions": versions(),
            })  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

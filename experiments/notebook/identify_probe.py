"""The identification's probe: a few unseen planes fitted to random throws, with and without the
continuation over the paths' length.

    python experiments/notebook/identify_probe.py --planes 4 --steps 5 --json docs/identification/cpu_probe.json

The planes are the first ``--planes`` episodes' planes of ``--eval-seed``'s evaluation (as
``experiments/identify_then_plan.py`` takes them), each thrown ``--throws`` times with uniform
random actions from its episode's launch point; the throws are recorded as flown (no noise). Each
fit (``ppt.identify``, one start from the prior's mean, ``--steps`` steps a stage) is scored per
plane by its RMS residual over the recorded points (metres), its parameter error (RMS over the
free coordinates, half-widths) and where 8 fresh random launches land on the fitted plane against
the true one (metres). Fits: ``continuation`` (the default horizons) and ``whole_path`` (one
stage, the whole path: the fit before the continuation).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt import identify as idf
from ppt.config import configure
from ppt.host import run_keys, unseen_fleet
from ppt.learn import evaluation, task
from ppt.report import write_json
from ppt.sim.design_model import template_fleet
from ppt.sim.throw import launch_from_action, throw
from ppt.versions import versions

FITS = {"continuation": idf.IdentifyConfig().horizons, "whole_path": (1.0,)}


def random_launches(key, launch_points: jax.Array, count: int, bounds):
    """``count`` launches (P, count, ...) of uniform random actions from each plane's launch point (P, 3)."""
    P = launch_points.shape[0]
    actions = jnp.asarray(bounds.low) + jax.random.uniform(key, (P * count, 3)) * jnp.asarray(bounds.high - bounds.low)
    launch = launch_from_action(actions, jnp.repeat(launch_points, count, axis=0), bounds)
    return jax.tree.map(lambda x: x.reshape(P, count, *x.shape[1:]), launch)


def probe(config, planes: int, throws: int, steps: int, fits: dict) -> dict:
    """Per fit: per plane residual, parameter error and fresh-landing error, and the fit's seconds."""
    unseen = unseen_fleet(config)
    template = template_fleet()
    tasks = evaluation.evaluation_tasks(config, unseen.num_designs, run_keys(config).evaluation)
    design, start = tasks.design[:planes], tasks.launch[0, :planes]
    bounds = config.task.bounds
    launch = random_launches(jax.random.key(3), start, throws, bounds)
    flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), launch)
    flown = throw(unseen.take(jnp.repeat(design, throws)), flat, jnp.zeros(3), config.flight)
    flown = jax.tree.map(lambda x: x.reshape(planes, throws, *x.shape[1:]), flown)
    recorded = idf.throws_from_flights(launch, flown, jnp.ones((planes, throws), bool))
    true_vertices = unseen.vertices[design]
    truth = np.asarray(task.design_parameters(true_vertices, config.ranges))
    fresh = random_launches(jax.random.key(9), start, 8, bounds)
    land = jax.jit(lambda v: idf.predicted_landings(template, v, fresh, config.flight))
    true_landing = np.asarray(land(true_vertices))
    prior = idf.design_prior(config.ranges)
    out = {}
    for name, horizons in fits.items():
        fit = idf.IdentifyConfig(starts=1, steps=steps, horizons=horizons)
        started = time.perf_counter()
        fitted = jax.block_until_ready(
            idf.identifier(config.ranges, config.flight, fit)(template, recorded, prior, jax.random.key(5))
        )
        out[name] = {
            "horizons": list(horizons),
            "seconds": time.perf_counter() - started,
            "residual": np.asarray(fitted.residual).tolist(),
            "parameter_error": np.sqrt(np.mean((np.asarray(fitted.parameters) - truth) ** 2, axis=-1)).tolist(),
            "landing_error": np.linalg.norm(np.asarray(land(fitted.vertices)) - true_landing, axis=-1)
            .mean(-1)
            .tolist(),
        }
        print(f"{name}: residual {np.round(out[name]['residual'], 4).tolist()} m, landing error "
              f"{np.round(out[name]['landing_error'], 3).tolist()} m", file=sys.stderr)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", help="the TrainConfig preset (its flights)")
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument("--planes", type=int, default=4)
    p.add_argument("--throws", type=int, default=5)
    p.add_argument("--steps", type=int, default=5, help="Levenberg-Marquardt steps a stage")
    p.add_argument("--fits", nargs="+", choices=list(FITS), default=list(FITS))
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    config = configure(args.preset, "multistep", [f"evaluation.seed={args.eval_seed}"])
    result = {
        "command": " ".join(["python", "experiments/notebook/identify_probe.py", *(sys.argv[1:] if argv is None else argv)]),
        "planes": args.planes, "throws": args.throws, "steps": args.steps, "eval_seed": args.eval_seed,
        "platform": jax.default_backend(), "versions": versions(),
        "fits": probe(config, args.planes, args.throws, args.steps, {k: FITS[k] for k in args.fits}),
    }  # fmt: skip
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

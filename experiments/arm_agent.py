"""The agent's launches given by the arm: a trained run's throws on unseen planes, each launch realised
by the arm's swing and flown from its hand, beside the same launch set by hand and the best launch.

    python experiments/arm_agent.py RUN_DIR --eval-seeds 1 2 3 --json docs/arm/agent_cpu.json

For each unseen set (``--eval-seeds``), the run's evaluation episodes are flown as the run scores
them (``ppt.learn.evaluation.evaluation_flights``: the policy's launches, set by hand). Then every
throw's launch (its pitch, yaw and speed, read from the flight's first state) is asked of the arm
(``ppt.sim.arm_inverse``: the release state, three rounds of correction through MuJoCo C's swing),
and the plane is flown from the hand's release with the hand's orientation, velocity and spin. The
arm is taken to stand where its hand lets go at the task's launch point, facing the target, as a
person throwing would: the throw starts there and the arm is asked for the yaw from the target's
bearing, so what differs from the hand-set throw is what the arm gives (its attitude, speed and
spin), not where it stands. Where the arm cannot meet a launch, it gives the release state nearest
to it. Each arm throw is also flown without the hand's spin, to tell the spin's part from the
attitude's and speed's.

Open loop: each throw's launch is the one the agent chose after the hand-set throws before it, so
the arm's misses are those of the agent's launches, not of an agent whose history held the arm's
throws. Beside them, the best launch within the run's launch bounds on the same planes and targets
(``ppt.oracle.best_launch``, ``--search``), set by hand.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt import oracle
from ppt.config import override
from ppt.host import run_keys, unseen_fleet
from ppt.learn import evaluation, task
from ppt.render import load_run
from ppt.report import write_json
from ppt.sim import arm
from ppt.sim import arm_inverse as inv
from ppt.sim.rotation import axis_angle, heading, quat_mul, yaw_turn
from ppt.sim.throw import Launch, throw
from ppt.versions import versions

SEARCHES = {"cheap": oracle.CHEAP, "medium": oracle.MEDIUM}


def asked_launches(trajectory: np.ndarray) -> np.ndarray:
    """(N, 3) pitch (degrees), yaw (degrees, ``launch_from_action``'s sense) and speed (m/s) of flights
    (N, T, 10) from their first velocity (a hand-set launch moves along its nose)."""
    v = trajectory[:, 0, 3:6]
    speed = np.linalg.norm(v, axis=-1)
    pitch = np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(speed, 1e-9), -1.0, 1.0)))
    return np.stack([pitch, np.degrees(np.asarray(heading(jnp.asarray(v)))), speed], -1)


def facing(start: np.ndarray, target: np.ndarray, asked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bearings (N,) of the targets from the launch points (radians, the launch yaw's sense) and
    the asked launches (N, 3) with their yaw taken from that bearing (degrees, within -180 to 180)."""
    bearing = np.asarray(heading(jnp.asarray(target - start)))
    relative = asked.copy()
    relative[:, 1] = (asked[:, 1] - np.degrees(bearing) + 180.0) % 360.0 - 180.0
    return bearing, relative


def arm_throws(fleet, design, start, target, asked, flight_config, model) -> dict:
    """The arm's throws of the asked launches (N, 3) on designs (N,) of ``fleet`` from the launch points
    ``start`` to ``target`` (N, 3), the arm facing each target: its misses, whether each launch is
    reachable (the release solve) and given within 0.1 m/s and 1 degree (the release flown)."""
    bearing, relative = facing(start, target, asked)
    postures = jnp.asarray(inv.starting_postures(), jnp.float32)
    aim = inv.solve_release(inv.chain_of(model), jnp.asarray(relative, jnp.float32), postures)
    release = inv.realise(inv.c_swings(model), aim).release
    errors = inv.launch_errors(release, jnp.asarray(relative, jnp.float32))
    turn = jnp.asarray(bearing, jnp.float32)
    up = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), (len(bearing), 3))
    launch = Launch(
        jnp.asarray(start), quat_mul(axis_angle(up, turn), release.quat), yaw_turn(release.velocity, turn),
        spin=yaw_turn(release.angular_velocity, turn),
    )  # fmt: skip
    planes, features = fleet.take(jnp.asarray(design)), task.task_features(jnp.asarray(start), jnp.asarray(target))

    def miss(launch):
        return -np.asarray(task.reward(throw(planes, launch, jnp.asarray(target), flight_config), features))

    return {
        "miss": miss(launch),
        "miss_without_spin": miss(launch.replace(spin=None)),  # the arm's attitude and speed alone
        "reachable": np.asarray(aim.miss) <= inv.REACHABLE,
        "within": np.asarray(errors.within()),
        "relative": relative,
    }


def one_set(config, state, search: oracle.SearchConfig, model) -> dict:
    """Hand, arm and best launch on ``config.evaluation.seed``'s unseen planes, per throw of the episodes."""
    unseen = unseen_fleet(config)
    tasks = evaluation.evaluation_tasks(config, unseen.num_designs, run_keys(config).evaluation)
    rewards, flights, _ = jax.jit(functools.partial(evaluation.evaluation_flights, config=config))(state, unseen, tasks)
    throws, episodes = rewards.shape
    design = np.tile(np.asarray(tasks.design), throws)
    start, target = (np.asarray(x).reshape(-1, 3) for x in (tasks.launch, tasks.target))
    asked = asked_launches(np.asarray(flights.trajectory).reshape(throws * episodes, *flights.trajectory.shape[2:]))
    arm_out = arm_throws(unseen, design, start, target, asked, config.flight, model)
    found = jax.jit(oracle.best_launch, static_argnums=(4, 5, 6))(
        unseen, jnp.asarray(design), jnp.asarray(start), jnp.asarray(target), config.task.bounds, config.flight,
        search, jax.random.PRNGKey(0),
    )  # fmt: skip
    per_throw = {
        "hand": -np.asarray(rewards),
        "arm": arm_out["miss"].reshape(throws, episodes),
        "arm_without_spin": arm_out["miss_without_spin"].reshape(throws, episodes),
        "best": np.asarray(found.miss).reshape(throws, episodes),
    }
    within = arm_out["within"].reshape(throws, episodes)
    relative = arm_out["relative"]
    return {
        "eval_seed": config.evaluation.seed,
        "mean_miss": {k: v.mean(axis=1).tolist() for k, v in per_throw.items()},
        "mean_miss_given": {k: float(v[within].mean()) for k, v in per_throw.items()},  # the launches the arm gives
        "reachable_share": float(arm_out["reachable"].mean()),
        "within_share": float(within.mean()),
        "asked": {
            name: {"min": float(relative[:, i].min()), "max": float(relative[:, i].max())}
            for i, name in enumerate(("pitch", "yaw_from_target", "speed"))
        },
        "per_launch": {"asked": relative.round(3).tolist(), "within": within.ravel().tolist(),
                       "hand": per_throw["hand"].ravel().round(4).tolist(), "arm": per_throw["arm"].ravel().round(4).tolist()},
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, help="a run folder of python -m ppt.train")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--search", choices=tuple(SEARCHES), default="cheap", help="the best launch's search")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    started = time.perf_counter()
    config, state, _ = load_run(args.run_dir)
    model = arm.build_arm_spec().compile()
    sets = []
    for seed in args.eval_seeds:
        sets.append(one_set(override(config, [f"evaluation.seed={seed}"]), state, SEARCHES[args.search], model))
        m = sets[-1]["mean_miss"]
        print(f"set {seed}: last throw hand {m['hand'][-1]:.3f} m, arm {m['arm'][-1]:.3f} m, best {m['best'][-1]:.3f} m; "
              f"{sets[-1]['within_share']:.1%} of the launches given within 0.1 m/s and 1 degree", file=sys.stderr)  # fmt: skip
    mean = {k: np.mean([s["mean_miss"][k] for s in sets], axis=0).tolist() for k in sets[0]["mean_miss"]}
    result = {
        "command": " ".join(["python", "experiments/arm_agent.py", *(sys.argv[1:] if argv is None else argv)]),
        "device": jax.devices()[0].device_kind, "run_config": {"setting": config.setting, "speed": config.task.bounds.speed},
        "search": args.search, "sets": sets, "mean_miss": mean,
        "arm_over_hand": (np.asarray(mean["arm"]) / np.asarray(mean["hand"])).tolist(),
        "seconds": time.perf_counter() - started, "versions": versions(),
    }  # fmt: skip
    print(f"over {len(sets)} sets, per throw: hand {np.round(mean['hand'], 3).tolist()}, arm {np.round(mean['arm'], 3).tolist()}, "
          f"best {np.round(mean['best'], 3).tolist()} m")  # fmt: skip
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

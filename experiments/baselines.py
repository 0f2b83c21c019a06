"""Other SAC implementations on ppt's task against ppt's learner, by wall time and by throws.

    python experiments/baselines.py [--budget-seconds 540] [--eval-every-seconds 20] [--learners ppt sb3]
        [--max-throws N] [--preset cpu] [--search cheap] [--torch-threads 1] [--json PATH] [key=value ...]
    python experiments/baselines.py --preset fast --learners ppt brax --search cheap design_filter=0 --json PATH   # GPU

Both learners train on the one-step task with n = 0 previous throws (``history=0``) on the same 10
training planes (``design_seed``), one after the other in this process, each for at most
``--budget-seconds`` of wall time, and both are scored by the same evaluation: the 300 episodes of
``ppt.learn.evaluation.evaluation_tasks`` on the 20 unseen planes of ``eval_seed`` (the planes, launch
points and targets that ``python -m ppt.train`` evaluates on), the deterministic policy, minus
ppt's reward (the miss in metres).

- ``ppt``: ppt's learner with the preset (``cpu``: what ``python -m ppt.train --setting onestep
  history=0`` runs without a GPU: 64 planes per step, 16 gradient steps per step, 12,288 throws),
  its compiled chunk as ``ppt.train`` compiles it. It stops at the end of its run or at the budget.
- ``sb3``: ``stable_baselines3.SAC("MlpPolicy", gymnasium.make("ppt/OneStep-v0", config=...))``
  with SB3's own defaults (learning rate 3e-4, initial temperature 1, one plane and one gradient
  step per throw: the paper's stack), and the sizes from the config (networks, batch, buffer,
  learning starts), which under ``cpu`` are SB3's defaults too. It stops at the budget. torch runs
  on one thread (``--torch-threads``): on the shared 2-core machine, with another process busy, two
  threads took 0.91 s per throw and one 0.023 s (docs/baselines.md).

- ``brax``: Brax's SAC (``brax.training.agents.sac.train``) on ``ppt.envs.brax_env.BraxEnv``, the
  jittable environment over the same functions, with ppt's sizes (``brax_settings``: planes and
  gradient steps per step, batch, replay, learning starts, learning rate, gamma, tau, widths) and
  Brax's own temperature (starting at 1, target entropy -|A|/2). Brax's loop runs all the run's
  throws (``--max-throws`` shortens it) and evaluates ``--brax-evals`` times with its own evaluator
  (deterministic, ``eval_episodes`` throws on the same unseen planes at random targets), minus whose
  time its clock runs; its final policy is scored on ppt's exact evaluation too (``final_exact``).

Why n = 0: SB3's ``MlpPolicy`` needs a flat observation, which the environment gives with a
pretrained VAE's latents or with no history. A VAE frozen inside the environment would not be the
one ppt's learner keeps training, so n = 0 is the setting in which both learners see exactly the
same six numbers (``ppt.learn.task.task_features``); its paper counterpart is the one-step n = 0
row (0.491 m).

Each learner's clock starts before it builds its planes and runs through setup, compiling and
training; evaluations pause it. A learner is evaluated when it starts training and whenever
``--eval-every-seconds`` of its clock have passed since the last (checked after every SB3 throw
and every ppt chunk of ``log_every`` steps), and at its end. The JSON (``--json``) holds the config,
the versions, the device, both curves (clock seconds, throws, gradient steps, mean and std of the
miss), each learner's phases, and the first clock time (and throws) at which each reached each
threshold: the paper's one-step n = 5 miss, its n = 0 miss, and ppt's own final miss in this run.
Needs ``pip install -e '.[baselines]'`` for the SB3 learner (Brax is one of ppt's own dependencies).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ppt import oracle
from ppt.config import PRESETS, configure, split_overrides, to_dict
from ppt.host import best_launch_misses, compiled_chunk, run_keys, sample_plane_sets, unseen_fleet
from ppt.learn import learner, relabel, task
from ppt.learn.config import ConfigError, TrainConfig
from ppt.learn.evaluation import evaluation_tasks
from ppt.report import write_json
from ppt.sim.model import Fleet, build_fleet
from ppt.versions import versions

LEARNERS = ("ppt", "sb3", "brax")
SEARCHES = {"cheap": oracle.CHEAP, "none": None}
# The paper's one-step misses on unseen planes (the paper's table of unseen-plane rewards: -0.3676 and -0.4913).
PAPER_MISS = {"paper_onestep_n5": 0.3676, "paper_onestep_n0": 0.4913}
BASELINE_PACKAGES = ("stable-baselines3", "torch", "gymnasium")


class Stopwatch:
    """A learner's wall clock: seconds since ``start``, less the time spent ``paused`` (evaluations)."""

    def __init__(self):
        self.started = time.perf_counter()
        self.excluded = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.started - self.excluded

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        began = time.perf_counter()
        try:
            yield
        finally:
            self.excluded += time.perf_counter() - began


def check_config(config: TrainConfig) -> None:
    """The configs both learners can train on and see alike; a ConfigError otherwise."""
    if config.setting != "onestep":
        raise ConfigError(f"the baselines run the one-step setting, got setting={config.setting}")
    if config.history != 0:
        raise ConfigError(
            f"history={config.history}: SB3's MlpPolicy needs a flat state, the same for both learners: history=0"
        )
    if config.critic != "reward":
        raise ConfigError("the baselines train Q: leave critic=reward")
    if config.identity == "privileged":
        raise ConfigError(
            "identity=privileged puts the design's parameters in ppt's state, which the environment lacks"
        )


class Evaluation:
    """The unseen planes, launch points and targets of ``config.eval_seed`` (E episodes of one throw),
    and a compiled scorer of a policy's actions on them: the misses of ``ppt.learn.evaluation.evaluate``."""

    def __init__(self, config: TrainConfig, unseen: Fleet):
        self.config, self.fleet, self.rng = config, unseen, run_keys(config).evaluation
        self.tasks = evaluation_tasks(config, unseen.num_designs, self.rng)
        # The state each episode's agent sees: the task features (n = 0), as the environment gives them.
        self.observations = np.asarray(task.task_features(self.tasks.launch[0], self.tasks.target[0]), np.float32)

        def misses(actions):
            t = self.tasks
            flight = relabel.fly(unseen, t.design, actions, t.launch[0], t.target[0], config)
            return -task.reward(flight, task.task_features(t.launch[0], t.target[0]))

        self._misses = jax.jit(misses)

    @property
    def episodes(self) -> int:
        return int(self.tasks.design.shape[0])

    def misses(self, actions: np.ndarray) -> np.ndarray:
        """(E,) the miss (metres) of actions (E, 3) in [-1, 1], one per episode."""
        actions = np.asarray(actions, np.float32)
        if actions.shape != (self.episodes, relabel.ACTION_DIM):
            raise ValueError(f"actions must have shape {(self.episodes, relabel.ACTION_DIM)}, got {actions.shape}")
        return np.asarray(self._misses(jnp.asarray(actions)))


def point(clock: Stopwatch, throws: int, gradient_steps: int, misses: np.ndarray) -> dict:
    return {
        "seconds": clock.elapsed(), "throws": int(throws), "gradient_steps": int(gradient_steps),
        "miss_mean": float(np.mean(misses)), "miss_std": float(np.std(misses)),
    }  # fmt: skip


def reached(curve: list[dict], threshold: float) -> dict | None:
    """The first point of ``curve`` whose mean miss is at most ``threshold``, or None."""
    return next(({"seconds": p["seconds"], "throws": p["throws"]} for p in curve if p["miss_mean"] <= threshold), None)


def run_ppt(
    config: TrainConfig,
    evaluation: Evaluation,
    budget: float,
    eval_every: float,
    max_throws: int | None = None,
    say: Callable = print,
) -> dict:
    """ppt's learner for ``config`` until its run ends, ``budget`` seconds of its clock pass or it has
    thrown ``max_throws`` planes, each checked after a chunk."""
    clock = Stopwatch()
    phases = {}
    train_designs = sample_plane_sets(config)[0]
    train_fleet = build_fleet(train_designs)
    trainer = learner.make_train(config, train_fleet)
    state = jax.block_until_ready(jax.jit(trainer.init)(jax.random.PRNGKey(config.seed), trainer.data))
    phases["setup_s"] = clock.elapsed()
    chunk = compiled_chunk(trainer.chunk, state, trainer.data)
    phases["compile_s"] = clock.elapsed() - phases["setup_s"]
    with clock.paused():
        evaluate = jax.jit(trainer.evaluate).lower(state, evaluation.fleet, evaluation.rng).compile()
    eval_seconds = 0.0

    def measure(steps: int) -> dict:
        nonlocal eval_seconds
        began = time.perf_counter()
        with clock.paused():
            misses = -np.asarray(evaluate(state, evaluation.fleet, evaluation.rng))[:, -1]
        eval_seconds += time.perf_counter() - began
        return point(clock, steps * config.envs, ppt_updates(config, steps), misses)

    curve, steps = [measure(0)], 0
    say(f"ppt: {curve[-1]['seconds']:.1f} s, 0 throws, miss {curve[-1]['miss_mean']:.3f} m")
    last = config.steps if max_throws is None else min(config.steps, -(-max_throws // config.envs))
    while steps < last and clock.elapsed() < budget:
        state, metrics = chunk(state)
        jax.block_until_ready(metrics)
        steps += config.log_every
        if clock.elapsed() - curve[-1]["seconds"] >= eval_every or steps >= last or clock.elapsed() >= budget:
            curve.append(measure(steps))
            p = curve[-1]
            say(f"ppt: {p['seconds']:.1f} s, {p['throws']} throws, miss {p['miss_mean']:.3f} m")
    phases["train_s"] = curve[-1]["seconds"] - phases["setup_s"] - phases["compile_s"]
    return {
        "curve": curve, **phases, "evaluate_s": eval_seconds, "throws": steps * config.envs,
        "finished_run": steps >= config.steps, "run_throws": config.throws,
    }  # fmt: skip


def ppt_updates(config: TrainConfig, steps: int) -> int:
    """SAC gradient steps of ppt's first ``steps`` training steps: G per step once the replay holds
    ``learning_starts`` throws (``ppt.learn.updates.sac_updates`` checks after the step's throws)."""
    held = np.arange(1, steps + 1) * config.envs
    return int(np.sum(held >= config.learning_starts)) * config.gradient_steps


def sb3_settings(config: TrainConfig) -> dict:
    """SB3's SAC keywords: its defaults, with the sizes of ``config`` (the cpu preset's are SB3's own)."""
    return {
        "buffer_size": config.buffer_size, "learning_starts": config.learning_starts,
        "batch_size": config.sac.batch_size, "policy_kwargs": {"net_arch": list(config.sac.hidden)},
    }  # fmt: skip


def run_sb3(
    config: TrainConfig,
    evaluation: Evaluation,
    budget: float,
    eval_every: float,
    max_throws: int | None = None,
    say: Callable = print,
    torch_threads: int = 1,
) -> dict:
    """SB3's SAC on ``gymnasium.make("ppt/OneStep-v0")`` of ``config`` until ``budget`` seconds of its
    clock pass or it has thrown ``max_throws`` planes; torch computes on ``torch_threads`` threads."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    import ppt.envs  # noqa: F401  (registers ppt/OneStep-v0)

    torch.set_num_threads(torch_threads)
    clock = Stopwatch()
    env = gym.make("ppt/OneStep-v0", config=config)
    model = SAC("MlpPolicy", env, seed=config.seed, verbose=0, **sb3_settings(config))
    setup = clock.elapsed()
    eval_seconds = 0.0

    def measure() -> dict:
        nonlocal eval_seconds
        began = time.perf_counter()
        with clock.paused():
            actions, _ = model.predict(evaluation.observations, deterministic=True)
            misses = evaluation.misses(actions)
        eval_seconds += time.perf_counter() - began
        return point(clock, model.num_timesteps, model._n_updates, misses)

    curve = []

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            curve.append(measure())
            say(f"sb3: {curve[-1]['seconds']:.1f} s, 0 throws, miss {curve[-1]['miss_mean']:.3f} m")

        def _on_step(self) -> bool:
            if clock.elapsed() - curve[-1]["seconds"] >= eval_every:
                curve.append(measure())
                p = curve[-1]
                say(f"sb3: {p['seconds']:.1f} s, {p['throws']} throws, miss {p['miss_mean']:.3f} m")
            return clock.elapsed() < budget

    model.learn(total_timesteps=max_throws or 10**9, callback=Budget())
    if curve[-1]["throws"] != model.num_timesteps:
        curve.append(measure())
    env.close()
    hyper = {
        "learning_rate": model.learning_rate, "batch_size": model.batch_size, "buffer_size": model.buffer_size,
        "learning_starts": model.learning_starts, "tau": model.tau, "gamma": model.gamma,
        "train_freq": model.train_freq.frequency, "gradient_steps": model.gradient_steps,
        "ent_coef": str(model.ent_coef), "target_entropy": float(model.target_entropy),
        "net_arch": list(config.sac.hidden), "torch_threads": torch.get_num_threads(),
    }  # fmt: skip
    return {
        "curve": curve, "setup_s": setup, "train_s": curve[-1]["seconds"] - setup, "evaluate_s": eval_seconds,
        "throws": int(model.num_timesteps), "settings": hyper,
    }  # fmt: skip


def brax_settings(config: TrainConfig, evals: int) -> dict:
    """Brax SAC's keywords with ppt's sizes: planes per step, gradient steps per step, batch, replay,
    learning starts, learning rate, gamma, tau and the networks' widths (its temperature, which
    starts at 1 and learns at 3e-4, and its target entropy -|A|/2 are Brax's own)."""
    return {
        "num_timesteps": config.throws, "episode_length": config.episode_throws, "num_envs": config.envs,
        "num_eval_envs": config.eval_episodes, "deterministic_eval": True, "num_evals": evals,
        "learning_rate": config.sac.learning_rate, "discounting": config.sac.gamma, "tau": config.sac.tau,
        "batch_size": config.sac.batch_size, "grad_updates_per_step": config.gradient_steps,
        "min_replay_size": config.learning_starts, "max_replay_size": min(config.buffer_size, config.throws),
        "seed": config.seed, "hidden_layer_sizes": tuple(config.sac.hidden),
    }  # fmt: skip


def run_brax(
    config: TrainConfig, evaluation: Evaluation, budget: float, eval_every: float, max_throws=None, say=print, evals=12
) -> dict:
    """Brax's SAC (``brax.training.agents.sac``) on ``ppt.envs.brax_env.BraxEnv`` for the run's throws
    (or ``max_throws``): Brax's loop cannot stop on a clock, so ``budget`` and ``eval_every`` do not
    apply; its ``evals`` evaluations (Brax's evaluator, deterministic, ``eval_episodes`` throws on the
    unseen planes of ``eval_seed`` at random targets) make the curve, on the clock less their time.
    The final policy is also scored on exactly ppt's evaluation (``final_exact``)."""
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from ppt.envs.brax_env import BraxEnv

    if max_throws is not None:
        config = dataclasses.replace(config, episodes=min(config.episodes, max_throws))
    clock = Stopwatch()
    settings = brax_settings(config, evals)
    keywords = {k: v for k, v in settings.items() if k != "hidden_layer_sizes"}
    networks = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=settings["hidden_layer_sizes"])
    train_env, eval_env = BraxEnv("onestep", config), BraxEnv("onestep", config, planes="unseen")
    curve = []

    def progress(step: int, metrics) -> None:
        seconds = clock.elapsed() - float(metrics.get("eval/walltime", 0.0))
        updates = max(0, step - config.learning_starts) // config.envs * config.gradient_steps
        miss, std = float(metrics["eval/episode_miss"]), float(metrics.get("eval/episode_miss_std", np.nan))
        curve.append({"seconds": seconds, "throws": int(step), "gradient_steps": int(updates),
                      "miss_mean": miss, "miss_std": std})  # fmt: skip
        say(f"brax: {seconds:.1f} s, {step} throws, miss {miss:.3f} m")

    make_policy, params, _ = brax_sac.train(
        train_env, eval_env=eval_env, network_factory=networks, progress_fn=progress, **keywords
    )
    actions, _ = make_policy(params, deterministic=True)(jnp.asarray(evaluation.observations), jax.random.PRNGKey(0))
    misses = evaluation.misses(np.asarray(actions))
    return {
        "curve": curve, "throws": config.throws, "settings": {**settings, "hidden_layer_sizes": list(config.sac.hidden)},
        "final_exact": {"miss_mean": float(misses.mean()), "miss_std": float(misses.std())},
        "curve_evaluator": "brax's: deterministic policy, the unseen planes of eval_seed at random targets",
    }  # fmt: skip


def device() -> dict:
    """What the numbers ran on."""
    cpu = next(
        (line.split(":", 1)[1].strip() for line in _cpuinfo() if line.startswith("model name")), platform.processor()
    )
    return {"jax_device": str(jax.devices()[0]), "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform()}


def _cpuinfo() -> list[str]:
    with contextlib.suppress(OSError):
        return Path("/proc/cpuinfo").read_text().splitlines()
    return []


def table(result: dict) -> str:
    """The markdown table of each learner's end and its time to each threshold."""
    names = list(result["thresholds"])
    head = "| learner | throws | clock s | final miss (m) | " + " | ".join(f"time to {n} (s, throws)" for n in names)
    rows = [head + " |", "| --- | ---: | ---: | ---: |" + " ---: |" * len(names)]
    for name, run in result["learners"].items():
        last = run["curve"][-1]
        cells = [f"{r['seconds']:.0f} s, {r['throws']}" if r else "not reached" for r in run["reached"].values()]
        rows.append(
            f"| {name} | {last['throws']} | {last['seconds']:.0f} | {last['miss_mean']:.3f} | {' | '.join(cells)} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value (python -m ppt.train --help lists them)")
    p.add_argument("--preset", choices=tuple(PRESETS), default="cpu", help="ppt's preset (tiny: for tests)")
    p.add_argument("--learners", nargs="+", choices=LEARNERS, default=list(LEARNERS), help="which to run, in order")
    p.add_argument("--budget-seconds", type=float, default=540.0, help="wall time per learner (its clock)")
    p.add_argument("--max-throws", type=int, help="also stop each learner once it has thrown this many planes")
    p.add_argument("--eval-every-seconds", type=float, default=20.0, help="clock seconds between evaluations")
    p.add_argument("--torch-threads", type=int, default=1, help="SB3's torch threads (see docs/baselines.md)")
    p.add_argument("--brax-evals", type=int, default=12, help="Brax's evaluations over its run (its curve)")
    p.add_argument("--search", choices=list(SEARCHES), default="cheap", help="the best launch on the same throws")
    p.add_argument("--json", type=Path, help="write everything here")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    try:
        if args.budget_seconds <= 0 or args.eval_every_seconds <= 0:
            raise ConfigError("--budget-seconds and --eval-every-seconds must be > 0")
        if args.torch_threads < 1:
            raise ConfigError(f"--torch-threads must be >= 1, got {args.torch_threads}")
        if args.brax_evals < 2:
            raise ConfigError(f"--brax-evals must be >= 2 (a start and an end), got {args.brax_evals}")
        if args.max_throws is not None and args.max_throws < 1:
            raise ConfigError(f"--max-throws must be >= 1, got {args.max_throws}")
        config = configure(args.preset, "onestep", ["history=0", *args.overrides, *overrides])
        check_config(config)
        if "brax" in args.learners and config.learning_starts >= config.throws:
            raise ConfigError(
                f"Brax's SAC needs more throws ({config.throws}) than learning_starts ({config.learning_starts})"
            )
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if "sb3" in args.learners:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            print("error: the sb3 learner needs stable-baselines3: pip install -e '.[baselines]'", file=sys.stderr)
            return 2
    started = time.perf_counter()
    unseen = unseen_fleet(config)
    evaluation = Evaluation(config, unseen)
    result = {
        "config": to_dict(config), "preset": args.preset, "command": ["experiments/baselines.py", *(argv or sys.argv[1:])],
        "budget_seconds": args.budget_seconds, "max_throws": args.max_throws,
        "eval_every_seconds": args.eval_every_seconds,
        "date": time.strftime("%Y-%m-%d"), "device": device(), "versions": versions(BASELINE_PACKAGES),
        "evaluation": {"eval_seed": config.eval_seed, "planes": unseen.num_designs, "episodes": evaluation.episodes},
        "learners": {},
    }  # fmt: skip
    if args.search != "none":
        best = best_launch_misses(config, unseen, evaluation.rng, SEARCHES[args.search])[:, -1]
        result["best_launch"] = {"search": args.search, "miss_mean": float(best.mean()), "miss_std": float(best.std())}
        print(f"best launch on the same unseen planes and targets ({args.search} search): {best.mean():.3f} m")
    runners = {"ppt": run_ppt, "sb3": run_sb3, "brax": run_brax}
    for name in args.learners:
        extra = {"sb3": {"torch_threads": args.torch_threads}, "brax": {"evals": args.brax_evals}}.get(name, {})
        load = os.getloadavg()
        run = runners[name](config, evaluation, args.budget_seconds, args.eval_every_seconds, args.max_throws, **extra)
        run["load_average_before_after"] = [load[0], os.getloadavg()[0]]  # 1-minute: other processes on the cores
        result["learners"][name] = run
    thresholds = dict(PAPER_MISS)
    if "ppt" in result["learners"]:
        thresholds["ppt_final"] = result["learners"]["ppt"]["curve"][-1]["miss_mean"]
    result["thresholds"] = thresholds
    for run in result["learners"].values():
        run["reached"] = {name: reached(run["curve"], value) for name, value in thresholds.items()}
    result["seconds"] = time.perf_counter() - started
    print(table(result))
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

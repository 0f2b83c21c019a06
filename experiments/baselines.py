"""Other SAC implementations on ppt's task against ppt's default learner, by wall time and by throws.

    python experiments/baselines.py --setting onestep --vae-checkpoint runs/vae/vae --seeds 0 1 2 \
        --eval-seeds 1 2 3 [--learners ppt sb3] [--budget-seconds 540] [--eval-every-seconds 60] \
        [--search cheap] [--torch-threads 2] [--json PATH] [key=value ...]
    python experiments/baselines.py --preset fast --learners ppt brax --vae-checkpoint ... --json PATH   # GPU

Every learner trains on the same task (``--setting``, the preset's history: n = 5 by default) and
training planes (``ppt.host.run_keys``), one after the other in this process, seed after seed
(``--seeds``), each for at most ``--budget-seconds`` of its own clock, and all are scored by ppt's
evaluation on the same unseen sets (``--eval-seeds``): per set the 300 episodes of
``ppt.learn.evaluation.evaluation_tasks``, each of which throws one unseen plane n + 1 times at fresh
targets, its history filled throw by throw from empty; the deterministic policy; the miss in metres
of every throw. A curve's miss is the last throw's (the one with the full history), averaged over
the sets; each point keeps every throw's mean per set.

- ``ppt``: ppt's default learner for the preset (``configure(preset, setting, [])``: without a GPU
  the ``cpu`` preset), built and trained as ``python -m ppt.train`` builds and trains it
  (``ppt.host``: its planes, its estimator's bank of practice planes, the initial state, the
  compiled chunk), and evaluated by its own compiled ``evaluate``. It stops at the end of its run or
  at the budget.
- ``sb3``: ``stable_baselines3.SAC("MlpPolicy", gymnasium.make("ppt/OneStep-v0" or
  "ppt/Multistep-v0", ...))`` with SB3's defaults (the paper's stack). The environment observes the
  paper's flat state, the task features and the latents of the n previous throws by a pretrained
  VAE frozen inside it (``--vae-checkpoint``, written by ``experiments/pretrain_vae.py``), the
  store of the same training planes. It stops at the budget. torch computes on ``--torch-threads``.
- ``brax``: Brax's SAC (``brax.training.agents.sac.train``) on ``ppt.envs.brax_env.BraxEnv``, the
  jittable environment over the same functions and the same frozen VAE, with ppt's sizes
  (``brax_settings``). Brax's loop runs all the run's throws (``--max-throws`` shortens it), so the
  throws equal ppt's; its curve is Brax's own evaluator (``--brax-evals`` points), which resets its
  environments before every episode, and its final policy is scored on ppt's evaluation
  (``final``).

SB3's and Brax's policies are scored by ``policy_misses``: each throw's state is built by the
environments' own functions (``ppt.envs.core``) from that episode's earlier throws, encoded by the
same frozen VAE, so the policy sees at evaluation what it saw in training.

Each learner's clock starts before it builds its planes and runs through setup, compiling and
training; evaluations pause it. A learner is evaluated when it starts training and whenever
``--eval-every-seconds`` of its clock have passed since the last (checked after every SB3 throw and
every ppt chunk of ``log_every`` steps), and at its end. The JSON (``--json``, rewritten after every
run) holds the config, the versions, the device, the best launch on each set (``--search``), each
learner's runs (one per seed: curve, phases, final scores) and its summary over the seeds: per
threshold of ``THRESHOLDS`` each seed's first point at or below it and the median, and the final
miss's mean and spread. Needs ``pip install -e '.[baselines]'`` for the SB3 learner.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ppt import checkpoint, oracle
from ppt.config import PRESETS, configure, override, split_overrides, to_dict
from ppt.envs import core
from ppt.host import (
    best_launch_misses,
    bound,
    build_fleets,
    compile_together,
    first_of_shapes,
    load_vae,
    lowered_training,
    practice_beside,
    run_keys,
    unseen_fleet,
)
from ppt.learn import learner
from ppt.learn import vae as vae_lib
from ppt.learn.config import SETTINGS, ConfigError, TrainConfig
from ppt.learn.evaluation import EvalTasks, evaluation_tasks
from ppt.report import write_json
from ppt.sim.model import Fleet
from ppt.versions import versions

LEARNERS = ("ppt", "sb3", "brax")
FLAT_STATE = ("sb3", "brax")  # the learners that see the environments' flat state (a frozen VAE's latents)
ENV_IDS = {"onestep": "ppt/OneStep-v0", "multistep": "ppt/Multistep-v0"}
SEARCHES = {"cheap": oracle.CHEAP, "medium": oracle.MEDIUM, "none": None}
# The misses a curve is timed to: the paper's one-step n = 5 miss on unseen planes (its table: -0.3676),
# then the project's CPU target and a tenth of a metre.
THRESHOLDS = {"paper_n5": 0.3676, "0.2": 0.2, "0.1": 0.1}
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


class EvalSet(NamedTuple):
    """One set of unseen planes (``evaluation.seed``) and the episodes ppt's evaluation throws on it."""

    eval_seed: int
    fleet: Fleet
    rng: jax.Array  # ``ppt.host.run_keys(config).evaluation``: what ppt's ``evaluate`` draws the episodes from
    tasks: EvalTasks


def evaluation_sets(config: TrainConfig, eval_seeds: list[int]) -> list[EvalSet]:
    """The unseen planes and episodes of each eval seed, as ``python -m ppt.train`` evaluates on them."""
    sets = []
    for seed in eval_seeds:
        c = override(config, [f"evaluation.seed={seed}"])
        fleet, rng = unseen_fleet(c), run_keys(c).evaluation
        sets.append(EvalSet(seed, fleet, rng, core.commit(evaluation_tasks(c, fleet.num_designs, rng))))
    return sets


def check_config(config: TrainConfig, learners: list[str], vae_checkpoint: Path | None) -> None:
    """What the learners cannot be compared on; a ConfigError otherwise."""
    if config.identity == "privileged":
        raise ConfigError(
            "identity=privileged puts the design's parameters in ppt's state, which no environment observes"
        )
    flat = [name for name in learners if name in FLAT_STATE]
    if flat and config.history and vae_checkpoint is None:
        raise ConfigError(
            f"{' and '.join(flat)} see the latents of a frozen pretrained VAE at history={config.history}: "
            "pass --vae-checkpoint OUT/vae (python experiments/pretrain_vae.py --out OUT writes one)"
        )
    if flat and vae_checkpoint is not None and not Path(vae_checkpoint).exists():
        raise ConfigError(f"--vae-checkpoint {vae_checkpoint}: no such checkpoint (experiments/pretrain_vae.py)")
    if "brax" in learners and config.learning_starts >= config.throws:
        raise ConfigError(
            f"Brax's SAC needs more throws ({config.throws}) than learning_starts ({config.learning_starts})"
        )


def episode_spec(config: TrainConfig, planes: Fleet) -> core.Spec:
    """The environments' spec for evaluation episodes, one per environment: a multistep spec gives each
    a single slot of previous throws, empty at its start, so throw k of an episode sees that episode's
    throws 0..k-1 and no other in either setting, as ppt's evaluation sees them."""
    return core.Spec(
        setting="multistep", history=config.history, designs=planes.num_designs, task=config.task,
        flight=config.flight, vae=config.vae,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnums=0)
def _observe(spec: core.Spec, state: core.EnvState, launch, target, vae) -> tuple[core.EnvState, jax.Array]:
    state = state.replace(launch=launch, target=target)
    return state, core.observe(spec, state, vae)


@functools.partial(jax.jit, static_argnums=0)
def _throw(spec: core.Spec, fleet: Fleet, state: core.EnvState, action) -> tuple[core.EnvState, jax.Array]:
    state, _, reward, _ = core.step(spec, fleet, state, action, jnp.ones(action.shape[0], bool))
    return state, -reward


def policy_misses(
    config: TrainConfig,
    eval_set: EvalSet,
    vae: vae_lib.VAEState | None,
    act: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """(E, n + 1) the miss of each throw of each episode of ``eval_set`` by a policy of the
    environments' flat state, ``act``: states (E, 6 + n * latent) -> actions (E, 3) in [-1, 1], all
    episodes at once, throw after throw. Each state is ``ppt.envs.core.observe``'s of the episode's
    own earlier throws, encoded by ``vae`` (the one frozen in the training environment), and each
    throw is ``core.step``'s, on the episode's unseen plane."""
    tasks = eval_set.tasks
    spec = episode_spec(config, eval_set.fleet)
    state = core.commit(core.empty(spec, tasks.design.shape[0]).replace(design=tasks.design))
    misses = []
    for launch, target in zip(tasks.launch, tasks.target):
        state, obs = _observe(spec, state, launch, target, vae)
        action = core.commit(jnp.asarray(act(np.asarray(obs)), jnp.float32))
        state, miss = _throw(spec, eval_set.fleet, state, action)
        misses.append(np.asarray(miss))
    return np.stack(misses, axis=1)


def scores(misses: dict[int, np.ndarray]) -> dict:
    """Misses (E, n + 1) per eval seed as a curve's numbers: ``miss_mean`` the last throw's over the
    sets' episodes (sets of equal size: the mean of the sets' means) and its spread, ``per_throw``
    each throw's, and per set (``sets``) each throw's mean."""
    last = np.stack([m[:, -1] for m in misses.values()])
    return {
        "miss_mean": float(last.mean()), "miss_std": float(last.std()),
        "per_throw": np.mean([m.mean(axis=0) for m in misses.values()], axis=0).tolist(),
        "sets": {str(seed): m.mean(axis=0).tolist() for seed, m in misses.items()},
    }  # fmt: skip


def point(clock: Stopwatch, throws: int, gradient_steps: int, misses: dict[int, np.ndarray]) -> dict:
    return {"seconds": clock.elapsed(), "throws": int(throws), "gradient_steps": int(gradient_steps), **scores(misses)}


def reached(curve: list[dict], threshold: float) -> dict | None:
    """The first point of ``curve`` whose mean miss is at most ``threshold``, or None."""
    return next(({"seconds": p["seconds"], "throws": p["throws"]} for p in curve if p["miss_mean"] <= threshold), None)


def summarize(runs: list[dict]) -> dict:
    """A learner's runs (one per seed) in a few numbers: per threshold each seed's first point at or
    below it and the median seconds and throws over the seeds (a seed that never got there counts as
    later than every other, so the median is None where half or more did not), and the final miss's
    mean and spread over the seeds, with each throw's mean."""

    def median(values: list[float]) -> float | None:
        m = float(np.median(values))
        return m if math.isfinite(m) else None

    times = {}
    for name, threshold in THRESHOLDS.items():
        firsts = [reached(run["curve"], threshold) for run in runs]
        times[name] = {
            "threshold": threshold, "per_seed": firsts, "seeds_reached": sum(f is not None for f in firsts),
            **{f"median_{k}": median([f[k] if f else math.inf for f in firsts]) for k in ("seconds", "throws")},
        }  # fmt: skip
    finals = np.array([run["final"]["miss_mean"] for run in runs])
    return {
        "seeds": [run["seed"] for run in runs], "reached": times,
        "final": {
            "miss_mean": float(finals.mean()), "miss_std_over_seeds": float(finals.std()),
            "per_seed": finals.tolist(),
            "per_throw": np.mean([run["final"]["per_throw"] for run in runs], axis=0).tolist(),
        },
    }  # fmt: skip


def run_ppt(
    config: TrainConfig,
    sets: list[EvalSet],
    budget: float,
    eval_every: float,
    max_throws: int | None = None,
    say: Callable = print,
) -> dict:
    """ppt's learner for ``config``, built as ``python -m ppt.train`` builds it, until its run ends,
    ``budget`` seconds of its clock pass or it has thrown ``max_throws`` planes, each checked after a chunk."""
    clock = Stopwatch()
    phases = {}
    train_fleet, _ = build_fleets(config)
    vae_init, rng = load_vae(config), jax.random.PRNGKey(config.seed)
    phases["setup_s"] = clock.elapsed()

    def compiled(practice):  # from the bank's shapes, the bank simulated meanwhile (``practice_beside``)
        return compile_together(lowered_training(learner.make_train(config, train_fleet, vae_init, practice), rng)[0])

    practice, training = practice_beside(config, train_fleet, compiled)
    trainer = learner.make_train(config, train_fleet, vae_init, practice)
    state = jax.block_until_ready(training["init"](rng, trainer.data))
    chunk = bound(training["chunk"], trainer.data)
    phases["compile_s"] = clock.elapsed() - phases["setup_s"]  # with the bank and the initial state
    with clock.paused():
        by_seed = {s.eval_seed: s for s in sets}  # sets whose planes vary in the same fields share one program
        sharing = first_of_shapes({seed: s.fleet for seed, s in by_seed.items()})
        programs = compile_together({
            seed: jax.jit(trainer.evaluate).lower(state, by_seed[seed].fleet, by_seed[seed].rng)
            for seed in dict.fromkeys(sharing.values())
        })  # fmt: skip
    eval_seconds = 0.0

    def measure(steps: int) -> dict:
        nonlocal eval_seconds
        began = time.perf_counter()
        with clock.paused():
            misses = {s.eval_seed: -np.asarray(programs[sharing[s.eval_seed]](state, s.fleet, s.rng)) for s in sets}
        eval_seconds += time.perf_counter() - began
        return point(clock, steps * config.envs, ppt_updates(config, steps), misses)

    curve, steps = [measure(0)], 0
    say(f"ppt seed {config.seed}: {curve[-1]['seconds']:.1f} s, 0 throws, miss {curve[-1]['miss_mean']:.3f} m")
    last = config.steps if max_throws is None else min(config.steps, -(-max_throws // config.envs))
    while steps < last and clock.elapsed() < budget:
        state, metrics = chunk(state)
        jax.block_until_ready(metrics)
        steps += config.log_every
        if clock.elapsed() - curve[-1]["seconds"] >= eval_every or steps >= last or clock.elapsed() >= budget:
            curve.append(measure(steps))
            p = curve[-1]
            say(f"ppt seed {config.seed}: {p['seconds']:.1f} s, {p['throws']} throws, miss {p['miss_mean']:.3f} m")
    phases["train_s"] = curve[-1]["seconds"] - phases["setup_s"] - phases["compile_s"]
    return {
        "curve": curve, "final": curve[-1], **phases, "evaluate_s": eval_seconds, "throws": steps * config.envs,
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
    sets: list[EvalSet],
    budget: float,
    eval_every: float,
    max_throws: int | None = None,
    say: Callable = print,
    vae: vae_lib.VAEState | None = None,
    torch_threads: int = 1,
) -> dict:
    """SB3's SAC on ``gymnasium.make(ENV_IDS[config.setting])`` of ``config`` with the frozen ``vae``
    until ``budget`` seconds of its clock pass or it has thrown ``max_throws`` planes; torch computes
    on ``torch_threads`` threads."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    import ppt.envs  # noqa: F401  (registers the environments)

    torch.set_num_threads(torch_threads)
    clock = Stopwatch()
    env = gym.make(ENV_IDS[config.setting], config=config, vae_state=vae)
    model = SAC("MlpPolicy", env, seed=config.seed, verbose=0, **sb3_settings(config))
    setup = clock.elapsed()
    eval_seconds = 0.0

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    def measure() -> dict:
        nonlocal eval_seconds
        began = time.perf_counter()
        with clock.paused():
            misses = {s.eval_seed: policy_misses(config, s, vae, act) for s in sets}
        eval_seconds += time.perf_counter() - began
        return point(clock, model.num_timesteps, model._n_updates, misses)

    curve = []

    def said() -> None:
        p = curve[-1]
        say(f"sb3 seed {config.seed}: {p['seconds']:.1f} s, {p['throws']} throws, miss {p['miss_mean']:.3f} m")

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            curve.append(measure())
            said()

        def _on_step(self) -> bool:
            if clock.elapsed() - curve[-1]["seconds"] >= eval_every:
                curve.append(measure())
                said()
            return clock.elapsed() < budget

    model.learn(total_timesteps=max_throws or 10**9, callback=Budget())
    if curve[-1]["throws"] != model.num_timesteps:
        curve.append(measure())
        said()
    env.close()
    hyper = {
        "learning_rate": model.learning_rate, "batch_size": model.batch_size, "buffer_size": model.buffer_size,
        "learning_starts": model.learning_starts, "tau": model.tau, "gamma": model.gamma,
        "train_freq": model.train_freq.frequency, "gradient_steps": model.gradient_steps,
        "ent_coef": str(model.ent_coef), "target_entropy": float(model.target_entropy),
        "net_arch": list(config.sac.hidden), "torch_threads": torch.get_num_threads(),
        "observation": list(env.observation_space.shape),
    }  # fmt: skip
    return {
        "curve": curve, "final": curve[-1], "setup_s": setup, "train_s": curve[-1]["seconds"] - setup,
        "evaluate_s": eval_seconds, "throws": int(model.num_timesteps), "settings": hyper,
    }  # fmt: skip


def brax_settings(config: TrainConfig, evals: int) -> dict:
    """Brax SAC's keywords with ppt's sizes: planes per step, gradient steps per step, batch, replay,
    learning starts, learning rate, gamma, tau and the networks' widths (its temperature, which
    starts at 1 and learns at 3e-4, and its target entropy -|A|/2 are Brax's own)."""
    return {
        "num_timesteps": config.throws, "episode_length": config.episode_throws, "num_envs": config.envs,
        "num_eval_envs": config.evaluation.episodes, "deterministic_eval": True, "num_evals": evals,
        "learning_rate": config.sac.learning_rate, "discounting": config.sac.gamma, "tau": config.sac.tau,
        "batch_size": config.sac.batch_size, "grad_updates_per_step": config.gradient_steps,
        "min_replay_size": config.learning_starts, "max_replay_size": min(config.buffer_size, config.throws),
        "seed": config.seed, "hidden_layer_sizes": tuple(config.sac.hidden),
    }  # fmt: skip


def run_brax(
    config: TrainConfig,
    sets: list[EvalSet],
    budget: float,
    eval_every: float,
    max_throws: int | None = None,
    say: Callable = print,
    vae: vae_lib.VAEState | None = None,
    evals: int = 12,
) -> dict:
    """Brax's SAC (``brax.training.agents.sac``) on ``ppt.envs.brax_env.BraxEnv`` with the frozen
    ``vae`` for the run's throws (or ``max_throws``): Brax's loop cannot stop on a clock, so
    ``budget`` and ``eval_every`` do not apply. Its ``evals`` evaluations (Brax's evaluator,
    deterministic, ``evaluation.episodes`` episodes on the unseen planes of the first set at random
    targets, the miss averaged over an episode's throws) make the curve, on the clock less their
    time. Brax resets its environments before it evaluates, so a one-step episode's throw there sees
    no previous throw. The final policy is scored on ppt's evaluation (``final``)."""
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from ppt.envs.brax_env import BraxEnv

    if max_throws is not None:
        config = dataclasses.replace(config, episodes=min(config.episodes, max(1, max_throws // config.episode_throws)))
    clock = Stopwatch()
    settings = brax_settings(config, evals)
    keywords = {k: v for k, v in settings.items() if k != "hidden_layer_sizes"}
    networks = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=settings["hidden_layer_sizes"])
    first = override(config, [f"evaluation.seed={sets[0].eval_seed}"])
    train_env = BraxEnv(config.setting, config, vae_state=vae)
    eval_env = BraxEnv(config.setting, first, planes="unseen", vae_state=vae)
    curve = []

    def progress(step: int, metrics) -> None:
        seconds = clock.elapsed() - float(metrics.get("eval/walltime", 0.0))
        updates = max(0, step - config.learning_starts) // config.envs * config.gradient_steps
        per_throw = 1 / config.episode_throws  # Brax sums a metric over an episode's steps
        miss = float(metrics["eval/episode_miss"]) * per_throw
        std = float(metrics.get("eval/episode_miss_std", np.nan)) * per_throw
        curve.append({"seconds": seconds, "throws": int(step), "gradient_steps": int(updates),
                      "miss_mean": miss, "miss_std": std})  # fmt: skip
        say(f"brax seed {config.seed}: {seconds:.1f} s, {step} throws, miss {miss:.3f} m")

    make_policy, params, _ = brax_sac.train(
        train_env, eval_env=eval_env, network_factory=networks, progress_fn=progress, **keywords
    )
    policy, key = jax.jit(make_policy(params, deterministic=True)), jax.random.PRNGKey(0)

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(policy(jnp.asarray(obs), key)[0])

    final = scores({s.eval_seed: policy_misses(config, s, vae, act) for s in sets})
    return {
        "curve": curve, "final": final, "throws": config.throws,
        "settings": {**settings, "hidden_layer_sizes": list(config.sac.hidden)},
        "curve_evaluator": (
            "brax's: deterministic policy, the unseen planes of the first set at random targets, environments "
            "reset before each episode, the miss averaged over an episode's throws"
        ),
    }  # fmt: skip


def device() -> dict:
    """What the numbers ran on."""
    cpu = next(
        (line.split(":", 1)[1].strip() for line in _cpuinfo() if line.startswith("model name")), platform.processor()
    )
    first = jax.devices()[0]
    return {
        "jax_device": str(first), "kind": first.device_kind, "cpu": cpu, "cores": os.cpu_count(),
        "platform": platform.platform(),
    }  # fmt: skip


def _cpuinfo() -> list[str]:
    with contextlib.suppress(OSError):
        return Path("/proc/cpuinfo").read_text().splitlines()
    return []


def table(result: dict) -> str:
    """The markdown table of each learner's final miss over its seeds and its median time to each threshold."""
    head = "| learner | seeds | final miss, last throw (m) | per throw (m) | "
    head += " | ".join(f"time to {t} m (median s, throws; seeds)" for t in THRESHOLDS.values())
    rows = [head + " |", "| --- | ---: | ---: | --- |" + " ---: |" * len(THRESHOLDS)]
    for name, entry in result["learners"].items():
        s = entry["summary"]
        cells = [
            f"{r['median_seconds']:.0f} s, {r['median_throws']:.0f}; {r['seeds_reached']}/{len(s['seeds'])}"
            if r["median_seconds"] is not None
            else f"not reached; {r['seeds_reached']}/{len(s['seeds'])}"
            for r in s["reached"].values()
        ]
        final = s["final"]
        rows.append(
            f"| {name} | {len(s['seeds'])} | {final['miss_mean']:.3f} +- {final['miss_std_over_seeds']:.3f} | "
            f"{', '.join(f'{m:.3f}' for m in final['per_throw'])} | {' | '.join(cells)} |"
        )
    best = [
        f"best launch on set {seed} ({b['search']} search): {b['miss_mean']:.3f} m (last throw)"
        for seed, b in result.get("best_launch", {}).items()
    ]
    return "\n".join([*rows, *([""] + best if best else [])])


def distinct(values: list[int], flag: str) -> list[int]:
    if len(set(values)) < len(values):
        raise ConfigError(f"{flag} must be distinct, got {values}")
    return values


def figures(results: list[dict], folder: Path) -> list[Path]:
    """Each learner's curves of ``results`` (this program's JSONs), the last throw's mean miss over the
    sets against its clock and against its throws, one line per seed, the paper's n = 5 miss beside:
    two PNGs in ``folder``."""
    import matplotlib.pyplot as plt

    from ppt.report import finish_figure

    folder.mkdir(parents=True, exist_ok=True)
    colours = dict(zip(LEARNERS, ("tab:blue", "tab:orange", "tab:green")))
    paths = []
    for axis, label, name in (("seconds", "clock (s)", "miss_against_seconds.png"),
                              ("throws", "throws", "miss_against_throws.png")):  # fmt: skip
        fig, ax = plt.subplots(figsize=(6, 4))
        for result in results:
            for learner_name, entry in result["learners"].items():
                for i, run in enumerate(entry["runs"]):
                    label_ = f"{learner_name}, seeds {entry['summary']['seeds']}" if i == 0 else None
                    curve = run["curve"]
                    ax.plot([p[axis] for p in curve], [p["miss_mean"] for p in curve], ".-",
                            color=colours.get(learner_name), alpha=0.7, label=label_)  # fmt: skip
        ax.axhline(THRESHOLDS["paper_n5"], color="k", ls=":", label="paper, one-step n = 5")
        ax.set_yscale("log")
        paths.append(finish_figure(fig, ax, folder / name, label, "mean miss of the last throw, unseen sets (m)"))
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="config overrides key=value (python -m ppt.train --help lists them)")
    p.add_argument("--setting", choices=SETTINGS, default="onestep", help="or setting=...; sizes follow the last")
    p.add_argument("--preset", choices=("auto", *PRESETS), default="auto", help="auto: fast with a GPU, cpu without")
    p.add_argument("--learners", nargs="+", choices=LEARNERS, default=["ppt", "sb3"], help="which to run, in order")
    p.add_argument("--seeds", type=int, nargs="+", help="training seeds, one after another (default: seed)")
    p.add_argument("--eval-seeds", type=int, nargs="+", help="sets of unseen planes (default: evaluation.seed)")
    p.add_argument("--vae-checkpoint", type=Path, help="the VAE frozen in sb3's and brax's environment (OUT/vae)")
    p.add_argument("--budget-seconds", type=float, default=540.0, help="wall time per learner and seed (its clock)")
    p.add_argument("--max-throws", type=int, help="also stop each learner once it has thrown this many planes")
    p.add_argument("--eval-every-seconds", type=float, default=20.0, help="clock seconds between evaluations")
    p.add_argument("--torch-threads", type=int, default=os.cpu_count(), help="SB3's torch threads (one per core)")
    p.add_argument("--brax-evals", type=int, default=12, help="Brax's evaluations over its run (its curve)")
    p.add_argument("--search", choices=list(SEARCHES), default="cheap", help="the best launch on the same episodes")
    p.add_argument("--best-launch-cache", type=Path, help="share best-launch searches (experiments/results.py's)")
    p.add_argument("--json", type=Path, help="write everything here")
    p.add_argument("--from-json", type=Path, nargs="+", help="run nothing: draw --figures from these JSONs")
    p.add_argument("--figures", type=Path, help="a folder for the figures (miss against clock and throws)")
    options, overrides = split_overrides(sys.argv[1:] if argv is None else list(argv))
    args = p.parse_args(options)
    if args.from_json:
        results = [json.loads(path.read_text()) for path in args.from_json]
        for path in figures(results, args.figures) if args.figures else []:
            print(f"wrote {path}")
        return 0
    try:
        if args.budget_seconds <= 0 or args.eval_every_seconds <= 0:
            raise ConfigError("--budget-seconds and --eval-every-seconds must be > 0")
        if args.torch_threads < 1:
            raise ConfigError(f"--torch-threads must be >= 1, got {args.torch_threads}")
        if args.brax_evals < 2:
            raise ConfigError(f"--brax-evals must be >= 2 (a start and an end), got {args.brax_evals}")
        if args.max_throws is not None and args.max_throws < 1:
            raise ConfigError(f"--max-throws must be >= 1, got {args.max_throws}")
        config = configure(args.preset, args.setting, [*args.overrides, *overrides])
        seeds = distinct(args.seeds or [config.seed], "--seeds")
        eval_seeds = distinct(args.eval_seeds or [config.evaluation.seed], "--eval-seeds")
        check_config(config, args.learners, args.vae_checkpoint)
        frozen = None
        if args.vae_checkpoint is not None and any(name in FLAT_STATE for name in args.learners):
            frozen = load_vae(dataclasses.replace(config, vae_checkpoint=str(args.vae_checkpoint)))
    except (ConfigError, checkpoint.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if "sb3" in args.learners:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            print("error: the sb3 learner needs stable-baselines3: pip install -e '.[baselines]'", file=sys.stderr)
            return 2
    started = time.perf_counter()
    sets = evaluation_sets(config, eval_seeds)
    result = {
        "config": to_dict(config), "preset": args.preset, "command": ["experiments/baselines.py", *(argv or sys.argv[1:])],
        "seeds": seeds, "budget_seconds": args.budget_seconds, "max_throws": args.max_throws,
        "eval_every_seconds": args.eval_every_seconds, "thresholds": THRESHOLDS,
        "vae_checkpoint": None if args.vae_checkpoint is None else str(args.vae_checkpoint),
        "date": time.strftime("%Y-%m-%d"), "device": device(), "versions": versions(BASELINE_PACKAGES),
        "evaluation": {"eval_seeds": eval_seeds, "planes": config.evaluation.designs, "episodes": config.evaluation.episodes,
                       "throws_per_episode": config.history + 1},
        "learners": {},
    }  # fmt: skip
    if SEARCHES[args.search] is not None:
        result["best_launch"] = {}
        for s in sets:
            c = override(config, [f"evaluation.seed={s.eval_seed}"])
            best = best_launch_misses(c, s.fleet, s.rng, SEARCHES[args.search], args.best_launch_cache)
            result["best_launch"][str(s.eval_seed)] = {"search": args.search, **scores({s.eval_seed: best})}
            print(f"best launch on set {s.eval_seed} ({args.search} search): {best[:, -1].mean():.3f} m (last throw)")
    runners = {"ppt": run_ppt, "sb3": run_sb3, "brax": run_brax}
    extras = {
        "sb3": {"vae": frozen, "torch_threads": args.torch_threads},
        "brax": {"vae": frozen, "evals": args.brax_evals},
    }
    runs = {name: [] for name in args.learners}
    for seed in seeds:
        seeded = dataclasses.replace(config, seed=seed)
        for name in args.learners:
            load = os.getloadavg()
            run = runners[name](
                seeded, sets, args.budget_seconds, args.eval_every_seconds, args.max_throws, **extras.get(name, {})
            )
            run["seed"], run["load_average_before_after"] = seed, [load[0], os.getloadavg()[0]]  # other processes
            runs[name].append(run)
            result["learners"][name] = {"runs": runs[name], "summary": summarize(runs[name])}
            result["seconds"] = time.perf_counter() - started
            if args.json:
                write_json(args.json, result)
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

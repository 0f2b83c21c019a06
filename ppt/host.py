"""The host side of training, written once for ``ppt.train`` (one run folder) and
``experiments/sweep.py`` (many seeds in one program): the plane sets and their fleets, a
pretrained VAE, the keys a run draws with, and the loop that advances the jitted chunks and
logs, evaluates and checkpoints between them.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import fcntl
import functools
import hashlib
import operator
import re
import sys
import threading
import time
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ppt import checkpoint, oracle, report
from ppt.learn import bank, evaluation, task
from ppt.learn import vae as vae_lib
from ppt.learn.config import ConfigError, TrainConfig
from ppt.sim.design_model import design_fleet, template_fleet
from ppt.sim.model import Fleet, build_fleet
from ppt.sim.plane import PlaneDesign, sample_designs
from ppt.sim.throw import TRAJECTORY_FEATURES

SPLITS = {"train": 0, "unseen": 1}
K = typing.TypeVar("K")


class RunKeys(NamedTuple):
    """The keys of what a run draws besides the agent (whose key is ``PRNGKey(seed)``): each
    folded from its seed with its own tag, so no two uses share a key even where seeds coincide.
    The training planes and the estimator's practice planes come from seed 0 in every run (every
    recorded run drew them so): runs differ by ``seed`` and the unseen sets by ``evaluation.seed``."""

    train_designs: jax.Array
    unseen_designs: jax.Array
    evaluation: jax.Array  # the evaluation's launches and targets (``ppt.learn.evaluation.evaluation_tasks``)
    practice_designs: jax.Array  # the planes only the estimator throws (``practice_fleet``)


def run_keys(config: TrainConfig) -> RunKeys:
    return RunKeys(
        jax.random.fold_in(jax.random.PRNGKey(0), 1),
        jax.random.fold_in(jax.random.PRNGKey(config.evaluation.seed), 2),
        jax.random.fold_in(jax.random.PRNGKey(config.evaluation.seed), 3),
        jax.random.fold_in(jax.random.PRNGKey(0), 4),
    )


# A wait longer than this says so again while it lasts, on a terminal every second, in a log or pipe
# every HEARTBEAT seconds, so that a still screen always means a stopped program.
HEARTBEAT = 30.0
TICK = 1.0  # on a terminal or a progress bar
QUIET_WAIT = 5.0  # without a progress bar, an evaluation says nothing for this long
_ticking: list[object] = []  # the waits that tick, innermost last: only the innermost shows


@contextlib.contextmanager
def ticking(show: Callable[[float], None], every: float, after: float | None = None) -> Iterator[None]:
    """Call ``show(seconds since the start)`` from a thread after ``after`` (default ``every``)
    seconds and then every ``every`` seconds until the block ends; a tick of a wait nested inside
    another shows only the inner one's."""
    token, done = object(), threading.Event()
    started = time.perf_counter()

    def tick():
        wait = every if after is None else after
        while not done.wait(wait):
            if _ticking and _ticking[-1] is token:
                show(time.perf_counter() - started)
            wait = every

    _ticking.append(token)
    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        _ticking.remove(token)


@contextlib.contextmanager
def stage(message: str, show: bool = True, tick: bool = True) -> Iterator[None]:
    """Say what a slow step does before it starts, that it goes on while it lasts (a running count
    of seconds on a terminal, a line every ``HEARTBEAT`` seconds elsewhere) and how long it took
    after. ``tick=False`` where the step prints its own progress."""
    if show:
        print(f"{message}...", flush=True)
    started, terminal = time.perf_counter(), show and sys.stdout.isatty()
    ticked = []

    def again(seconds: float) -> None:
        ticked.append(seconds)
        if terminal:
            sys.stdout.write(f"\r  {seconds:.0f} s")
            sys.stdout.flush()
        else:
            print(f"  still {message[0].lower()}{message[1:]}: {seconds:.0f} s so far", flush=True)

    ticks = ticking(again, TICK if terminal else HEARTBEAT) if show and tick else contextlib.nullcontext()
    try:
        with ticks:
            yield
    except BaseException:
        if terminal and ticked:
            print(flush=True)  # the error's line after the count, not on it
        raise
    if show:
        print(f"{chr(13) if terminal and ticked else ''}  done in {time.perf_counter() - started:.1f} s", flush=True)


class Clock:
    """Wall seconds per named phase of a run (compile, train, evaluate, ...), for ``timing.json``:
    compile time told apart from run time."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - started


PLANE_SETS = {"train": ("train_designs", "designs"), "unseen": ("unseen_designs", "evaluation.designs")}


def sample_plane_set(config: TrainConfig, name: str, progress: bool = False) -> tuple[PlaneDesign, dict]:
    """The ``train`` designs (``run_keys``) or the ``unseen`` ones (``evaluation.seed``), through the
    reachability filter when ``design_filter`` > 0, and the filter's record ({} without one)."""
    key, count_field = PLANE_SETS[name]
    rng, count = getattr(run_keys(config), key), operator.attrgetter(count_field)(config)
    if config.design_filter <= 0:
        return sample_designs(rng, count, config.ranges), {}
    message = f"keeping {count} {name} designs that reach the targets within {config.design_filter} m"
    with stage(message, progress, tick=False):  # the filter prints a line per batch
        try:
            designs, seen = oracle.usable_designs(
                rng, count, config.ranges, config.task, config.design_filter, progress=progress
            )
        except ValueError as err:
            raise ConfigError(f"design_filter: {err}") from err
    return designs, {k: v for k, v in seen.items() if k != "median_best_miss"}


def sample_plane_sets(config: TrainConfig, progress: bool = False) -> tuple[PlaneDesign, PlaneDesign, dict]:
    """The training and the unseen designs (``sample_plane_set``), and the filter's record of each."""
    sets = {name: sample_plane_set(config, name, progress) for name in PLANE_SETS}
    return sets["train"][0], sets["unseen"][0], {name: info for name, (_, info) in sets.items() if info}


def build_fleets(config: TrainConfig, progress: bool = False) -> tuple[Fleet, Fleet]:
    """The training and the unseen planes as batched ``mjx.Model`` fleets."""
    train, unseen, _ = sample_plane_sets(config, progress)
    with stage(f"building the MuJoCo models of {config.designs} + {config.evaluation.designs} planes", progress):
        return build_fleet(train), build_fleet(unseen)


def unseen_fleet(config: TrainConfig, progress: bool = False) -> Fleet:
    """The unseen planes of ``evaluation.seed`` alone (``build_fleets``' second): an evaluation needs
    neither the training planes' models nor, with ``design_filter``, their filter's search."""
    designs, _ = sample_plane_set(config, "unseen", progress)
    with stage(f"building the MuJoCo models of {config.evaluation.designs} unseen planes", progress):
        return build_fleet(designs)


def practice_fleet(config: TrainConfig, progress: bool = False) -> Fleet | None:
    """The ``estimator.designs`` planes the estimator alone practises on, drawn from the ranges
    (no reachability filter: it learns to read planes, not to throw them), or None where there are
    none (its bank is then of the training planes: ``practice_source``). Built in JAX
    (``design_fleet``): the fast preset's 4,096 planes took seconds through MuJoCo's compiler, one
    plane at a time."""
    count = config.estimator.designs if config.estimates else 0
    if not count:
        return None
    with stage(f"building the {count} planes the estimator practises on", progress):
        designs = sample_designs(run_keys(config).practice_designs, count, config.ranges)
        return jax.jit(design_fleet)(designs.vertices, template_fleet())


def bank_of_throws(
    fleet: Fleet,
    throws: int,
    rng: jax.Array,
    config: TrainConfig,
    chunk: int = 2048,
    stop: threading.Event | None = None,
) -> bank.PracticeBank:
    """``throws`` throws of every design of ``fleet`` with uniform random actions, simulated about
    ``chunk`` throws at a time (``bank.simulated_histories``), as a ``bank.PracticeBank``. Once
    ``stop`` is set it stops between two of those calls (``concurrent.futures.CancelledError``)."""
    per = max(1, chunk // throws)
    fly = jax.jit(functools.partial(bank.simulated_histories, config=config))  # a config is not hashable
    trajectories, masks, actions = [], [], []
    for i, start in enumerate(range(0, fleet.num_designs, per)):
        if stop is not None and stop.is_set():
            raise concurrent.futures.CancelledError("the bank was stopped")
        design = jnp.arange(start, min(fleet.num_designs, start + per), dtype=jnp.int32)
        key = jax.random.fold_in(rng, i)
        action = jax.random.uniform(jax.random.fold_in(key, 1), (design.shape[0], throws, 3), minval=-1, maxval=1)
        trajectory, mask = fly(fleet, design, action, key)
        trajectories.append(np.asarray(trajectory))
        masks.append(np.asarray(mask))
        actions.append(np.asarray(action))
    return bank.PracticeBank(
        trajectory=jnp.asarray(np.concatenate(trajectories)),
        mask=jnp.asarray(np.concatenate(masks)),
        action=jnp.asarray(np.concatenate(actions)),
        target=task.design_parameters(fleet.vertices, config.ranges),
    )


def practice_source(
    config: TrainConfig, train_fleet: Fleet, progress: bool = False, stop: threading.Event | None = None
) -> bank.PracticeBank | None:
    """The estimator's bank (``learner.make_train``'s ``practice``): ``estimator.throws`` throws of
    each of its own planes (``practice_fleet``), or of the training planes where it has none of its
    own; None where the state holds no estimate. ``stop``: see ``bank_of_throws``."""
    if not config.estimates:
        return None
    fleet = practice_fleet(config, progress)
    planes = train_fleet if fleet is None else fleet
    with stage(practice_message(config, planes.num_designs), progress):
        key = jax.random.fold_in(run_keys(config).practice_designs, 1)
        return bank_of_throws(planes, config.estimator.throws, key, config, stop=stop)


def practice_message(config: TrainConfig, planes: int) -> str:
    return f"simulating {config.estimator.throws} throws of each of {planes} planes for the estimator"


def practice_shapes(config: TrainConfig, train_fleet: Fleet) -> bank.PracticeBank | None:
    """The shapes and types of ``practice_source``'s bank (``jax.ShapeDtypeStruct`` leaves), found
    without a throw: all that compiling the programs that read the bank needs."""
    if not config.estimates:
        return None
    planes, throws = config.estimator.designs or train_fleet.num_designs, config.estimator.throws
    trajectory, mask = jax.eval_shape(
        functools.partial(bank.simulated_histories, config=config), train_fleet,
        jax.ShapeDtypeStruct((planes,), jnp.int32), jax.ShapeDtypeStruct((planes, throws, 3), jnp.float32),
        jax.random.PRNGKey(0),
    )  # fmt: skip
    vertices = jax.ShapeDtypeStruct((planes, *train_fleet.vertices.shape[1:]), train_fleet.vertices.dtype)
    target = jax.eval_shape(functools.partial(task.design_parameters, ranges=config.ranges), vertices)
    return bank.PracticeBank(trajectory, mask, jax.ShapeDtypeStruct((planes, throws, 3), jnp.float32), target)


T = typing.TypeVar("T")


def practice_beside(
    config: TrainConfig,
    train_fleet: Fleet,
    work: Callable[[bank.PracticeBank | None], T],
    progress: bool = False,
    clock: Clock | None = None,
) -> tuple[bank.PracticeBank | None, T]:
    """The estimator's bank (``practice_source``) and ``work(its shapes)``, the bank simulated on a
    second thread while ``work`` runs on this one. Compiling the programs that read the bank needs
    its shapes alone (``practice_shapes``), so the bank's thousands of flights and the compiler
    keep two cores (or the GPU and a core) busy at once instead of one after the other. A Ctrl-C
    or an error in ``work`` stops the bank between two of its calls. ``clock``: the wait for the
    bank after ``work``, as its phase ``bank``."""
    shapes = practice_shapes(config, train_fleet)
    if shapes is None:
        return None, work(None)
    if progress:
        print(f"{practice_message(config, shapes.num_designs)}, meanwhile:", flush=True)
    stop = threading.Event()
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="bank") as pool:
        pending = pool.submit(practice_source, config, train_fleet, False, stop)
        try:
            done = work(shapes)
        except BaseException:
            stop.set()
            raise
        waiting = clock.phase("bank") if clock is not None else contextlib.nullcontext()
        with waiting, stage("finishing the estimator's bank", progress and not pending.done()):
            return pending.result(), done


def default_search() -> oracle.SearchConfig:
    """How hard the best-launch search looks: on a GPU as the documented results' (``MEDIUM``: within
    a few millimetres of ``THOROUGH`` there at a fraction of its time), cheaply (about a minute) on a CPU."""
    return oracle.MEDIUM if jax.default_backend() == "gpu" else oracle.CHEAP


def evaluation_best_launch(
    config: TrainConfig, fleet: Fleet, rng: jax.Array, search: oracle.SearchConfig, seed: int = 0
) -> oracle.BestLaunch:
    """The best launch found on exactly the episodes an evaluation with ``rng`` throws on
    ``fleet``, fields (T, E, ...): an achievable miss, beside which the agent's tells learning
    from reach. ``seed`` is the search's (CEM's)."""
    tasks = evaluation.evaluation_tasks(config, fleet.num_designs, rng)
    return jax.jit(oracle.best_launch_episodes, static_argnums=(4, 5, 6))(
        fleet, tasks.design, tasks.launch, tasks.target, config.task.bounds, config.flight, search,
        jax.random.PRNGKey(seed),
    )  # fmt: skip


def best_launch_misses(
    config: TrainConfig, fleet: Fleet, rng: jax.Array, search: oracle.SearchConfig, cache: Path | None = None
) -> np.ndarray:
    """(E, T) the best launch's miss (metres), shaped like an evaluation's rewards.

    The search does not depend on any agent, so runs that evaluate on the same episodes may share
    it: with a ``cache`` folder, a search already made on exactly these inputs is read back (see
    ``best_launch_key``), and while one process searches, others after the same key wait for it."""
    if cache is None:
        return np.asarray(evaluation_best_launch(config, fleet, rng, search).miss).T
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"{best_launch_key(config, fleet, rng, search)}.npy"
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            return np.load(path)
        misses = best_launch_misses(config, fleet, rng, search)
        report.replace_atomically(path, lambda f: np.save(f, misses))  # a search cut off leaves no entry
        return misses


def best_launch_key(config: TrainConfig, fleet: Fleet, rng: jax.Array, search: oracle.SearchConfig) -> str:
    """A digest of everything the best-launch search reads: the fleet's arrays and static fields,
    the episodes' designs, launch points and targets, the task's bounds, the flight and the search,
    and the kind of device that searches (another rounds differently); a run that differs only in
    its training shares it. The physics is the code's, as the simulator is (``PhysicsConfig()``)."""
    tasks = evaluation.evaluation_tasks(config, fleet.num_designs, rng)
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves((fleet, tasks)):
        array = np.asarray(leaf)
        digest.update(f"{array.dtype}{array.shape}".encode())
        digest.update(array.tobytes())
    # the treedef names MJX's static NumPy fields (the physics', the same in every fleet) by address
    structure = re.sub(r" at 0x[0-9a-f]+", "", repr(jax.tree.structure(fleet)))
    device = jax.devices()[0].device_kind
    digest.update(repr((structure, config.task.bounds, config.flight, search, device)).encode())
    return digest.hexdigest()[:24]


def _vae_like(config: vae_lib.VAEConfig, points: int) -> Any:
    dummy = np.zeros((1, points, TRAJECTORY_FEATURES), np.float32)
    return jax.eval_shape(lambda: vae_lib.init(jax.random.PRNGKey(0), dummy, np.ones((1, points), bool), config))


def _differing_field(config: TrainConfig, stored: checkpoint.Arrays) -> str | None:
    """The one ``vae.*`` size (or ``vae.parts``) with which the config would match the stored VAE, as ``key=value``."""
    sizes = sorted({d for shape, _ in stored.values() for d in shape})
    hints = typing.get_type_hints(vae_lib.VAEConfig)
    fields = sorted(dataclasses.fields(vae_lib.VAEConfig), key=lambda f: f.name != "parts")  # parts first
    for field in fields:
        values = vae_lib.PARTS if field.name == "parts" else sizes if hints[field.name] is int else ()
        for value in values:
            try:
                candidate = dataclasses.replace(config.vae, **{field.name: value})
            except ValueError:
                continue
            if value != getattr(config.vae, field.name) and not checkpoint.differences(
                stored, _vae_like(candidate, config.flight.record_points)
            ):
                return f"vae.{field.name}={value}"
    return None


def load_vae(config: TrainConfig) -> vae_lib.VAEState | None:
    """The pretrained VAE named by the config, or None; a missing or mismatched one is an error
    that names the config field to change."""
    if not config.vae_checkpoint:
        return None
    try:
        return checkpoint.load(config.vae_checkpoint, _vae_like(config.vae, config.flight.record_points))
    except checkpoint.MismatchError as err:
        field = _differing_field(config, err.stored)
        if field is None:
            raise
        key = field.split("=")[0]
        current = getattr(config.vae, key.split(".")[1])
        raise ConfigError(
            f"the pretrained VAE {config.vae_checkpoint} has {field}, this run {key}={current}: set {field} "
            "or choose another vae_checkpoint"
        ) from None


def to_host(x) -> np.ndarray:
    """A (possibly sharded over several hosts) array, whole, on this host."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


class CSVLog:
    """Appends rows to a CSV file, writing the header once."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, rows: list[dict]) -> None:
        if not rows:
            return
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            if new:
                writer.writeheader()
            writer.writerows(rows)


def read_log(path: Path) -> list[list[str]] | None:
    """A run's CSV log (header first), None where there is none. A last row cut off by a kill is
    left out; a file that is no such log is a one-line ``ConfigError`` that names it."""
    if not path.exists():
        return None
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise ConfigError(f"{path} is not a CSV log ({err}); move it aside to resume without it") from None
    if not rows:
        return rows
    if "step" not in rows[0]:
        raise ConfigError(f"{path} has no step column, so it is not this run's log; move it aside to resume")
    step = rows[0].index("step")

    def whole(row: list[str]) -> bool:
        return len(row) == len(rows[0]) and row[step].isdigit()

    if rows[1:] and not whole(rows[-1]):
        rows.pop()  # a write cut off
    broken = next((i for i, row in enumerate(rows[1:], 2) if not whole(row)), None)
    if broken is not None:
        raise ConfigError(f"{path}: line {broken} is not a row of this log; mend or move the file to resume")
    return rows


def truncate_csv(path: Path, last_step: int) -> None:
    """Keep the header and the rows of steps <= last_step (rows written after a checkpoint), and
    drop a last row cut off (``read_log``, whose errors leave the file as it is)."""
    rows = read_log(path)
    if not rows:
        return
    step = rows[0].index("step")
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([rows[0], *(r for r in rows[1:] if int(r[step]) <= last_step)])


def metric_rows(metrics: dict, first_step: int, envs: int) -> list[dict]:
    host = {k: np.asarray(v) for k, v in metrics.items()}
    count = len(next(iter(host.values())))
    rows = []
    for i in range(count):
        step = first_step + i + 1
        row = {"step": step, "throws": step * envs}
        row.update({k: repr(float(v[i])) if v.dtype.kind == "f" else int(v[i]) for k, v in sorted(host.items())})
        rows.append(row)
    return rows


def eval_rows(rewards: dict[str, np.ndarray], step: int, envs: int) -> list[dict]:
    rows = []
    for split, r in rewards.items():
        for t, s in report.summarize(r).items():
            rows.append({
                "step": step, "throws": step * envs, "split": SPLITS[split], "throw_number": t,
                "mean": repr(s["mean"]), "std": repr(s["std"]),
            })  # fmt: skip
    return rows


class RunLog:
    """One run's logs in ``folder``: metrics.csv, eval.csv and TensorBoard (x axis: throws). A run
    resumed after step ``resumed_at`` purges TensorBoard's later events, so no step shows twice."""

    def __init__(self, folder: Path, envs: int, resumed_at: int | None = None):
        from tensorboardX import SummaryWriter

        folder.mkdir(parents=True, exist_ok=True)
        self.envs = envs
        self.metrics, self.evals = CSVLog(folder / "metrics.csv"), CSVLog(folder / "eval.csv")
        purge = None if resumed_at is None else resumed_at * envs + 1
        self.writer = SummaryWriter(str(folder / "tensorboard"), purge_step=purge)

    def chunk(self, metrics: dict, first_step: int) -> None:
        rows = metric_rows(metrics, first_step, self.envs)
        self.metrics.write(rows)
        for row in rows:  # NaN (no update yet) is left out
            for key, value in row.items():
                if key not in ("step", "throws") and np.isfinite(float(value)):
                    self.writer.add_scalar(f"train/{key}", float(value), row["throws"])

    def evaluation(self, rewards: dict[str, np.ndarray], step: int) -> None:
        self.evals.write(eval_rows(rewards, step, self.envs))
        for split, r in rewards.items():
            self.writer.add_scalar(f"eval/{split}_reward", float(r[:, -1].mean()), step * self.envs)

    def close(self) -> None:
        self.writer.close()


def checkpoint_due(config: TrainConfig, index: int, since_save: float, chunk_seconds: float) -> bool:
    """After chunk ``index``: every ``checkpoints.every`` chunks, at the end, and whenever waiting
    for the next chunk would let ``checkpoints.seconds`` pass without a checkpoint."""
    every, seconds = config.checkpoints.every, config.checkpoints.seconds
    timed = seconds > 0 and since_save + chunk_seconds > seconds
    return (index + 1) % every == 0 or index + 1 == config.chunks or timed


def evaluating(bar, step: int) -> contextlib.AbstractContextManager:
    """An evaluation's wait said while it lasts (tens of seconds on a CPU): on the progress bar
    ``bar`` a count of seconds every second, without one (None) a line after ``QUIET_WAIT`` seconds
    and then every ``HEARTBEAT``."""
    what = f"evaluating at step {step} on the training and unseen planes"
    if bar is not None:
        return ticking(lambda seconds: bar.set_postfix_str(f"{what}: {seconds:.0f} s"), TICK)
    return ticking(lambda seconds: print(f"  {what}: {seconds:.0f} s so far", flush=True), HEARTBEAT, after=QUIET_WAIT)


def fleet_shapes(fleet: Fleet) -> tuple:
    """What a program compiled for ``fleet`` depends on: which fields vary between its planes (its
    tree) and their arrays' shapes and types."""
    return jax.tree.structure(fleet), tuple((x.shape, x.dtype) for x in jax.tree.leaves(fleet))


def first_of_shapes(fleets: dict[K, Fleet]) -> dict[K, K]:
    """Each key of ``fleets`` -> the first key whose fleet has its shapes (``fleet_shapes``): the
    fleets one compiled evaluation serves."""
    first: dict[tuple, K] = {}
    return {key: first.setdefault(fleet_shapes(fleet), key) for key, fleet in fleets.items()}


def lowered_chunk(chunk: Callable, state: Any, data: Any, **jit_options) -> jax.stages.Lowered:
    """``chunk`` (state, data) -> (state, metrics) lowered once for ``state`` (donated) and ``data``,
    the run's planes and bank, arrays or their shapes (``jax.ShapeDtypeStruct``: it can compile
    before the bank exists, ``practice_beside``). The data stay an argument of the program rather
    than constants compiled into it (``learner.TrainData``); ``bound`` gives it them."""
    return jax.jit(chunk, donate_argnums=0, **jit_options).lower(state, data)


def lowered_training(trainer: Any, rng: jax.Array, state: Any = None) -> tuple[dict[str, jax.stages.Lowered], Any]:
    """The lowered ``chunk`` of ``trainer`` (a ``learner.Trainer``), and its ``init`` where no
    ``state`` was restored, for the trainer's data as they stand (arrays or shapes:
    ``practice_beside``); and the state's shapes they were lowered for, which the evaluation's
    programs are lowered for too. ``init`` runs with key ``rng``. ``compile_together`` compiles them."""
    like = state if state is not None else jax.eval_shape(trainer.init, rng, trainer.data)
    lowered = {"chunk": lowered_chunk(trainer.chunk, like, trainer.data)}
    if state is None:
        lowered["init"] = jax.jit(trainer.init).lower(rng, trainer.data)
    return lowered, like


def compile_threads(programs: int, backend: str | None = None) -> int:
    """Threads to compile ``programs`` programs on: one each beside an accelerator, whose host's
    cores sit idle while XLA compiles (one H200: the chunk, the initial state and the evaluation in
    51 s side by side against 66 s one by one, ``docs/benchmarks.md``); one on the CPU backend,
    where side by side was slower (two cores: 44 s against 40 s)."""
    return 1 if (jax.default_backend() if backend is None else backend) == "cpu" else max(1, programs)


def compile_together(lowered: dict[K, jax.stages.Lowered], threads: int | None = None) -> dict[K, jax.stages.Compiled]:
    """XLA's compiles of ``lowered`` on ``threads`` threads (``compile_threads`` where None). XLA
    lets go of Python's lock while it compiles, so programs on threads of their own compile side by
    side; tracing and lowering, which hold the lock, stay with the caller. A Ctrl-C or a failed
    compile cancels those not started; those under way run to their end at the interpreter's exit,
    as a compile on the main thread would before its Ctrl-C."""
    threads = compile_threads(len(lowered)) if threads is None else threads
    pool = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="compile")
    try:
        pending = {name: pool.submit(program.compile) for name, program in lowered.items()}
        return {name: future.result() for name, future in pending.items()}
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def bound(program: Callable[[Any, Any], Any], data: Any) -> Callable[[Any], Any]:
    """A compiled chunk with its data, as ``run_chunks`` calls it: with the state alone."""
    return lambda state: program(state, data)  # a compiled program takes no keywords


def run_chunks(
    config: TrainConfig,
    chunk: Callable,
    evaluate: Callable[[Any], dict[str, np.ndarray]],
    state: Any,
    start_step: int,
    logs: list[RunLog],
    save: Callable[[Any, int], None] | None = None,
    timing: CSVLog | None = None,
    seeds: int | None = None,
    progress: bool = True,
    clock: Clock | None = None,
) -> tuple[Any, dict[str, np.ndarray] | None]:
    """Advance ``state`` from ``start_step`` to the end of the run, chunk by chunk, logging each
    chunk's metrics into ``logs``, evaluating (``evaluate``: state -> rewards per split) every
    ``evaluation.every`` chunks and at the end, and calling ``save`` when a checkpoint is due.

    seeds: the size of a leading seed axis of the metrics and rewards (one log per seed), or None.
    progress: a progress bar; otherwise a line per chunk. clock: times the phases train, evaluate
    and checkpoint. Returns the state and the last rewards.
    """
    from tqdm import tqdm

    c, per_chunk = config, config.log_every * config.envs * (seeds or 1)
    split = (lambda tree, i: {k: v[i] for k, v in tree.items()}) if seeds else (lambda tree, i: tree)
    bar = tqdm(total=c.throws * (seeds or 1), initial=start_step * c.envs * (seeds or 1), unit="throw",
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    step, rewards, saved_at = start_step, None, time.perf_counter()
    clock = clock or Clock()
    try:
        for index in range(start_step // c.log_every, c.chunks):
            started = time.perf_counter()
            with clock.phase("train"):
                state, metrics = chunk(state)
                metrics = {k: to_host(v) for k, v in metrics.items()}
            elapsed = time.perf_counter() - started
            for i, log in enumerate(logs):
                log.chunk(split(metrics, i), step)
            step += c.log_every
            if timing is not None:
                timing.write([{"step": step, "seconds": repr(elapsed), "throws_per_s": repr(per_chunk / elapsed)}])
            if (index + 1) % c.evaluation.every == 0 or index + 1 == c.chunks:
                with clock.phase("evaluate"), evaluating(bar if progress else None, step):
                    rewards = evaluate(state)
                for i, log in enumerate(logs):
                    log.evaluation(split(rewards, i), step)
            saved = save is not None and checkpoint_due(c, index, time.perf_counter() - saved_at, elapsed)
            if saved:
                with clock.phase("checkpoint"):
                    save(state, step)
                saved_at = time.perf_counter()
            status = {"miss_m": f"{float(np.nanmean(metrics['miss'])):.2f}", "throws/s": f"{per_chunk / elapsed:.0f}"}
            if progress:
                bar.set_postfix(status)
                bar.update(per_chunk)
            else:
                print(f"step {step}/{c.steps}: miss {status['miss_m']} m, {status['throws/s']} throws/s"
                      + (", checkpoint saved" if saved else ""), flush=True)  # fmt: skip
    finally:
        bar.close()
    return state, rewards

"""The learner's configuration: ``TrainConfig``, one frozen dataclass tree with its validation.

Every setting of a training run lives here (nested: ``sac``, ``vae``, ``estimator``, ``task``,
``flight``, ``ranges``, and the groups that one part of the programs reads: ``evaluation``,
``planner``, ``checkpoints``), and every combination that cannot train is refused as it is built, with
a one-line ``ConfigError``, before anything compiles. The world's physics is not a setting: every
run flies the plane model of docs/physics.md (``ppt.sim.model.PhysicsConfig()``). The programs
around the learner build these from presets, ``key=value`` overrides and JSON (``ppt.config``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ppt.learn.estimator import EstimatorConfig
from ppt.learn.sac import SACConfig
from ppt.learn.task import TaskConfig
from ppt.learn.vae import VAEConfig
from ppt.sim.plane import DesignRanges
from ppt.sim.throw import FlightConfig

SETTINGS = ("onestep", "multistep")
IDENTITIES = ("vae+estimate", "vae", "summary", "privileged", "estimate", "none")
LATENT_IDENTITIES = ("vae+estimate", "vae")  # the states that hold the VAE's latents of the previous throws
ESTIMATED_IDENTITIES = ("vae+estimate", "estimate")  # the states that hold the estimator's reading of the plane
FITTED_IDENTITIES = (*ESTIMATED_IDENTITIES, "privileged")  # the states that hold the plane's design parameters
ACTION_FRAMES = ("world", "target")
CRITICS = ("reward", "miss")


class ConfigError(ValueError):
    """A config that cannot be built; its message is one line meant for the user."""


def at_least(config, prefix: str, low: float, names: tuple[str, ...], unit: str = "") -> None:
    """A one-line ``ConfigError`` for the first of ``names`` (fields of ``config``, shown after
    ``prefix``) that is not a finite number >= ``low``."""
    for name in names:
        value = getattr(config, name)
        if not (np.isfinite(value) and value >= low):
            raise ConfigError(f"{prefix}{name} must be >= {low}{unit}, got {value}")


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """The periodic evaluation of a run (``ppt.learn.evaluation``, ``ppt.host.run_chunks``).

    every: chunks between evaluations (and one at the end). designs: the unseen planes, drawn with
    ``seed`` (a set of unseen planes and their episodes' launches and targets: the studies' sets).
    episodes: evaluation episodes over those planes in turn, a whole number per plane.
    """

    every: int = 4
    designs: int = 20
    seed: int = 1
    episodes: int = 300

    def __post_init__(self):
        at_least(self, "evaluation.", 1, ("every", "designs", "episodes"))
        if self.episodes % self.designs:
            raise ConfigError(
                f"evaluation.episodes ({self.episodes}) must be a multiple of evaluation.designs ({self.designs})"
            )


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The decision-time planner that every evaluation wraps around the policy
    (``ppt.learn.evaluation.planned_action``). Its ranges are checked here, what it needs of the
    rest of the config (``critic=miss``, a state that holds the plane) in ``TrainConfig``. It lives
    here, not beside its code, because ``ppt.learn.residual`` and ``evaluation`` import this module.

    refine_steps: with ``critic=miss``, evaluation's launches are the policy's mode moved by this
      many Gauss-Newton steps towards the critics' predicted hit (``ppt.learn.sac.refine_to_zero_outcome``:
      planning on the learned miss at decision time, no simulator); 0: the policy's mode.
    residual_width: with ``refine_steps``, each refinement step corrects the critics' predicted
      outcome (the miss) by what the plane's previous throws of the episode say of it
      (``ppt.learn.residual``: their paths turned to the launch's heading and scored at the current
      target, against the critics' prediction for them), each weighted by a Gaussian of this width
      in pitch and speed (action units, of 2 across the bounds); 0: no correction.
    fit_steps: with ``critic=miss``, ``history`` and a state that holds the plane's parameters
      (``identity`` ``vae+estimate``, ``estimate`` or ``privileged``), evaluation first moves those parameters by
      this many Gauss-Newton steps so that the critics' predictions explain the episode's previous
      throws (``ppt.learn.residual.fit_plane``), then acts and refines on the fitted state; 0: none.
    fit_prior: the weight, per squared design half-width, of the plane's distance from where the
      fit started, beside the throws' squared residuals (metres squared): how far a few throws
      may move it.
    """

    refine_steps: int = 0
    residual_width: float = 0.0
    fit_steps: int = 0
    fit_prior: float = 1.0

    def __post_init__(self):
        at_least(self, "planner.", 0, ("refine_steps", "fit_steps"))
        at_least(self, "planner.", 0, ("residual_width",), unit=" (action units)")
        if not (np.isfinite(self.fit_prior) and self.fit_prior > 0):
            raise ConfigError(f"planner.fit_prior must be > 0, got {self.fit_prior}")


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    """The run loop's checkpoints (``ppt.host.checkpoint_due``, ``ppt.train.Runner.save``).

    every: chunks between checkpoints (and one at the end); sooner where ``seconds`` of wall time
    would pass otherwise (0: chunks only), so an interrupted run loses less than that. The run
    folder keeps the latest ``ppt.train.KEEP_CHECKPOINTS``.
    """

    every: int = 4
    seconds: float = 60.0

    def __post_init__(self):
        at_least(self, "checkpoints.", 1, ("every",))
        at_least(self, "checkpoints.", 0, ("seconds",))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run.

    setting: ``onestep`` (episodes of one throw; each of the ``designs`` planes in the store keeps
      its previous throws across episodes) or ``multistep`` (episodes of ``history + 1`` throws of
      one plane, the history empty at the start of each episode). Either way an episode's plane is
      one of the ``designs`` training planes at random.
    history: n, the number of previous throws whose latents the agent sees.
    identity: what the agent's state tells of its plane besides the task features: ``vae+estimate``
      (the default: the VAE latents of the n previous throws and the estimate of ``estimate`` from
      the same throws, which the test-time fit moves), ``vae`` (the
      paper: the VAE latents of the n previous throws), ``summary`` (per previous throw its launch
      velocity, its last valid point's x and y and its flight time, from the stored trajectory), ``privileged`` (the
      plane's true design parameters, ``ppt.learn.task.design_parameters``; the history goes
      unused), ``estimate`` (those parameters as estimated from the n previous throws by a network
      that learns, beside the agent, to regress known planes' parameters from histories of a bank
      of their throws, and the fraction of the n throws held; ``ppt.learn.estimator``,
      set by ``estimator``) or ``none`` (the task features alone). The history still sets a multistep episode's
      length, so ``none`` and ``privileged`` throw the same episodes as ``vae``.
    envs: planes thrown in parallel per training step; ``episodes`` in all, rounded up to whole
      rounds of ``envs`` episodes (and the rounds to whole chunks of ``log_every`` steps).
    gradient_steps: SAC gradient steps per training step (G); ``learning_starts`` throws with
      uniform random actions come first.
    vae_update_every: k; the VAE takes an Adam step on every k consecutive throws' trajectories.
    relabel: the fraction of every SAC batch whose targets are redrawn from the task's target
      distribution, each reward recomputed from the stored trajectory (``ppt.learn.relabel.relabel``;
      0: the paper). A throw's flight does not depend on its target, so one throw tells how well its
      launch would have served any target: hindsight relabelling, exact up to the record interval.
    action_frame: ``world`` (the paper: the launch yaw and the state's direction as they are) or
      ``target`` (the yaw counted from the target's bearing, and the direction turned with it,
      ``ppt.learn.task.task_features``). A throw turned about the vertical through its launch
      flies the same path turned (no wind, flat ground, launches above the origin), so in the
      target frame one map from distance and heights to a launch serves every bearing.
    critic: what SAC's critics regress: ``reward`` (the paper: Q) or ``miss`` (the vector from the
      target to the nearest point of the throw's path, in ``action_frame``, with Q the learning
      reward of its length; ``ppt.learn.task.miss_vectors``, ``ppt.learn.sac``'s outcome critic).
      The miss is a cone in the launch, its kink where the best launch is; the vector is smooth
      there, so a critic can place that launch more precisely. In a multistep episode it scores
      each throw by its own miss: the agent aims every throw as well as its history allows,
      rather than valuing what a throw will tell the ones after it.
    bank_share: the share of every SAC batch made of the estimator's bank of random launches
      (``ppt.learn.bank.bank_transitions``; in multistep with ``critic=miss``), each aimed at
      a target of the task's distribution with a uniform yaw, its state read from other throws of
      its plane: the critics learn launches across the whole action box, not only the policy's,
      so that a search on them (``planner.refine_steps``, ``planner.fit_steps``) meets fewer launches they never
      saw. 0: none (the replay alone).
    design_filter: keep only designs whose median best miss over random targets, by a grid of
      launches (``ppt.oracle.FILTER_GRID``), is below this (metres; 0: keep all); see ``ppt.oracle``.
    vae_checkpoint: a pretrained VAE (``experiments/pretrain_vae.py``'s ``vae`` folder) or "".
    evaluation: the periodic evaluation's unseen planes, episodes and period (``EvaluationConfig``).
    planner: the decision-time planner around the policy in every evaluation: the refinement, the
      correction by previous throws and the plane's fit (``PlannerConfig``).
    checkpoints: how often the run loop checkpoints and how many it keeps (``CheckpointConfig``).
    """

    setting: str = "multistep"
    history: int = 5
    identity: str = "vae"
    designs: int = 10
    design_filter: float = 0.0
    envs: int = 64
    episodes: int = 3072
    gradient_steps: int = 16
    learning_starts: int = 100
    buffer_size: int = 1_000_000
    vae_update_every: int = 64
    relabel: float = 0.0
    action_frame: str = "world"
    critic: str = "reward"
    bank_share: float = 0.0
    vae_checkpoint: str = ""
    seed: int = 0
    log_every: int = 12
    evaluation: EvaluationConfig = EvaluationConfig()
    planner: PlannerConfig = PlannerConfig()
    checkpoints: CheckpointConfig = CheckpointConfig()
    sac: SACConfig = SACConfig()
    vae: VAEConfig = VAEConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    task: TaskConfig = TaskConfig()
    flight: FlightConfig = FlightConfig()
    ranges: DesignRanges = DesignRanges()

    def __post_init__(self):
        if self.setting not in SETTINGS:
            raise ConfigError(f"setting must be one of {SETTINGS}, got {self.setting!r}")
        at_least(self, "", 1, ("designs", "envs", "episodes", "log_every", "vae_update_every"))
        if self.identity not in IDENTITIES:
            raise ConfigError(f"identity must be one of {IDENTITIES}, got {self.identity!r}")
        if self.estimates and self.estimator.throws < self.history:
            raise ConfigError(
                f"estimator.throws ({self.estimator.throws}) must be at least history ({self.history}):"
                " a banked history is n throws of one plane"
            )
        if not (0 <= self.history <= 64):
            raise ConfigError(f"history must be in [0, 64], got {self.history}")
        if not (np.isfinite(self.design_filter) and self.design_filter >= 0):
            raise ConfigError(f"design_filter must be >= 0 metres, got {self.design_filter}")
        if self.gradient_steps < 0 or self.learning_starts < 0:
            raise ConfigError("gradient_steps and learning_starts must be >= 0")
        k, b = self.vae_update_every, self.envs
        if b % k and k % b:
            raise ConfigError(f"vae_update_every ({k}) must divide envs ({b}) or be a multiple of it")
        if self.buffer_size < self.envs:
            raise ConfigError(f"buffer_size ({self.buffer_size}) must hold at least one step's {self.envs} throws")
        if self.gradient_steps and self.learning_starts > self.throws:
            raise ConfigError(
                f"learning_starts ({self.learning_starts}) must not exceed the run's {self.throws} throws, or nothing is learned"
            )
        if not (0.0 <= self.relabel <= 1.0):
            raise ConfigError(f"relabel must be a fraction in [0, 1], got {self.relabel}")
        if self.action_frame not in ACTION_FRAMES:
            raise ConfigError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if self.critic not in CRITICS:
            raise ConfigError(f"critic must be one of {CRITICS}, got {self.critic!r}")
        if not (0.0 <= self.bank_share < 1.0):
            raise ConfigError(f"bank_share must be a fraction in [0, 1), got {self.bank_share}")
        if self.bank_share and not self.estimates:
            raise ConfigError(
                f"bank_share mixes the estimator's bank into SAC batches: it needs identity one of {ESTIMATED_IDENTITIES}"
            )
        if self.bank_share and self.critic != "miss" and self.setting != "onestep":
            raise ConfigError(
                "bank_share with a multistep critic of Q: a banked throw has no next throw to bootstrap; use critic=miss"
            )
        if self.bank_share and self.estimator.throws <= self.history:
            raise ConfigError(
                f"bank_share needs estimator.throws ({self.estimator.throws}) > history ({self.history}):"
                " a banked transition is one throw of a plane and a history of n others"
            )
        planner = self.planner
        if planner.refine_steps and self.critic != "miss":
            raise ConfigError(f"planner.refine_steps > 0 only with critic=miss, got {planner.refine_steps}")
        if planner.residual_width and not planner.refine_steps:
            raise ConfigError(
                "planner.residual_width corrects the refined launches by previous throws: it needs planner.refine_steps > 0"
            )
        if planner.fit_steps and not (self.critic == "miss" and self.identity in FITTED_IDENTITIES):
            raise ConfigError(
                f"planner.fit_steps > 0 only with critic=miss and identity one of "
                f"{FITTED_IDENTITIES} (a state that holds the plane's parameters), got {planner.fit_steps}"
            )

    @property
    def encodes(self) -> bool:
        """Whether the state holds the VAE's latents of the previous throws."""
        return self.identity in LATENT_IDENTITIES

    @property
    def estimates(self) -> bool:
        """Whether the state holds the estimator's reading of the plane (``ppt.learn.estimator``)."""
        return self.identity in ESTIMATED_IDENTITIES

    @property
    def episode_throws(self) -> int:
        return 1 if self.setting == "onestep" else self.history + 1

    @property
    def steps(self) -> int:
        """Training steps (each throws ``envs`` planes), in whole chunks."""
        rounds = math.ceil(self.episodes / self.envs) * self.episode_throws
        return math.ceil(rounds / self.log_every) * self.log_every

    @property
    def chunks(self) -> int:
        return self.steps // self.log_every

    @property
    def throws(self) -> int:
        return self.steps * self.envs

    @property
    def replay_capacity(self) -> int:
        """No larger than the run needs: the buffer of a short run never holds empty slots."""
        return min(self.buffer_size, self.throws)

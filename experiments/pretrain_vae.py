"""Pretrain the trajectory VAE on simulated throws, then measure what its latents know.

1. Collect: random designs from the feasible ranges, each thrown with random launches (batched).
2. Train: Adam 1e-3, 15 epochs by default (the paper's setting), with a progress bar; once per KL
   weight given (``--beta 1 0.1``), all on the same throws from the same initialization.
3. Save: parameters, optimizer state and feature normalization (orbax) under OUT/vae (OUT/beta_<b>/vae
   with several betas).
4. Report: held-out reconstruction error per feature group, the decoder's learned standard deviation,
   NLL and KL per trajectory and the number of active latents (OUT/metrics.json, one entry per beta;
   ``--json`` writes a copy elsewhere), a figure of trajectories beside their reconstructions
   (reconstructions.png), and probes on held-out throws of 10 new designs: k-nearest-neighbour design
   identification and a linear (ridge) prediction of the winglet height (mean C/C' z), each against
   the same probe on a trivial summary of the trajectory (landing x, y and flight time).

    python experiments/pretrain_vae.py                     # small CPU default
    python experiments/pretrain_vae.py --train-designs 256 --beta 1 0.1 0.01 --json docs/vae_probes_cpu.json
    python experiments/pretrain_vae.py --train-designs 1024 --throws 32 --batch 512   # GPU
    python experiments/pretrain_vae.py --parts position    # a VAE on positions only (training: vae.parts=position)
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import optax
from tqdm import tqdm

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ppt import checkpoint  # noqa: E402
from ppt.learn import vae  # noqa: E402
from ppt.sim.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.sim.plane import sample_designs, vertex_index  # noqa: E402
from ppt.sim.throw import ActionBounds, launch_from_action, throw  # noqa: E402
from ppt.versions import versions  # noqa: E402

GROUPS = {"position": slice(0, 3), "velocity": slice(3, 6), "quaternion": slice(6, 10)}
CODE = ("ppt/learn/vae.py", "experiments/pretrain_vae.py")
ROOT = Path(__file__).resolve().parent.parent


def collect(rng: jax.Array, designs, throws: int, physics: PhysicsConfig):
    """Throw every design ``throws`` times at random launches: trajectories, masks, summaries."""
    fleet = build_fleet(designs, physics)
    n = fleet.num_designs
    index = jnp.repeat(jnp.arange(n), throws)
    b = ActionBounds()
    low, high = jnp.array([-5.0, -30.0, 5.0]), jnp.array([25.0, 30.0, 11.0])
    actions = jax.random.uniform(rng, (n * throws, 3), minval=jnp.maximum(low, b.low), maxval=jnp.minimum(high, b.high))
    launch = launch_from_action(actions, jnp.array([0.0, 0.0, 3.0]))
    flight = jax.jit(throw)(fleet.take(index), launch, jnp.zeros(3))
    ok = np.asarray(~flight.diverged)
    summary = np.concatenate(
        [np.asarray(flight.landing_position[:, :2]), np.asarray(flight.landing_time)[:, None]], axis=1
    )
    return (np.asarray(flight.trajectory)[ok], np.asarray(flight.mask)[ok], np.asarray(index)[ok], summary[ok])


def code_commit() -> dict[str, str | bool | None]:
    """The last commit of the code that makes these numbers, and whether it is edited since.

    ``versions()["commit"]`` is the checkout's HEAD, which in a shared tree may be someone else's later
    (and dirty) commit; this names the VAE's and this script's own.
    """
    try:
        git = ["git", "-C", str(ROOT)]
        commit = subprocess.run([*git, "log", "-1", "--format=%H", "--", *CODE], capture_output=True, text=True)
        edited = subprocess.run([*git, "status", "--porcelain", "--", *CODE], capture_output=True, text=True)
    except OSError:
        return {"commit": None, "edited": None}
    return {"commit": commit.stdout.strip() or None, "edited": bool(edited.stdout.strip())}


def average_loss(params, normalizer, trajectories, mask, rng, config: vae.VAEConfig):
    """The loss before the likelihood one, for comparison: squared error averaged over valid values + beta * KL."""
    x = normalizer(trajectories)
    mean, _, mu, log_var = vae.TrajectoryVAE(config).apply({"params": params}, x, mask, rng)
    mse = jnp.where(mask[..., None], (mean - x) ** 2, 0.0).sum() / jnp.maximum(mask.sum() * x.shape[-1], 1)
    kl = vae.kl_divergence(mu, log_var).mean()
    return mse + config.beta * kl, {"reconstruction": mse, "kl": kl, "mse": mse}


def average_update(state: vae.VAEState, trajectories, mask, rng, config: vae.VAEConfig):
    """``vae.update`` with ``average_loss``."""
    (total, parts), grads = jax.value_and_grad(average_loss, has_aux=True)(
        state.params, state.normalizer, trajectories, mask, rng, config
    )
    updates, opt_state = vae.optimizer(config).update(grads, state.opt_state, state.params)
    return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state), {
        "loss": total,
        **parts,
    }


UPDATES = {"likelihood": vae.update, "average": average_update}


def train(state, traj, mask, rng, config: vae.VAEConfig, epochs: int, batch: int, update=vae.update):
    """Adam over shuffled minibatches; the state and the last batch's metrics of every epoch."""
    step = jax.jit(lambda s, x, m, r: update(s, x, m, r, config))
    batches = max(1, len(traj) // batch)
    history = []
    with tqdm(total=epochs * batches, desc=f"VAE beta={config.beta:g}", unit="step") as bar:
        for epoch in range(epochs):
            order = np.asarray(jax.random.permutation(jax.random.fold_in(rng, epoch), len(traj)))
            for i in range(batches):
                idx = order[i * batch : (i + 1) * batch]
                r = jax.random.fold_in(rng, 10_000 + epoch * batches + i)
                state, metrics = step(state, jnp.asarray(traj[idx]), jnp.asarray(mask[idx]), r)
                bar.update()
            history.append({k: float(v) for k, v in metrics.items()} | {"epoch": epoch + 1})
            bar.set_postfix(nll=f"{history[-1]['reconstruction']:.1f}", kl=f"{history[-1]['kl']:.2f}")
    return state, history


def feature_groups(parts: str) -> dict[str, slice]:
    """The groups of ``GROUPS`` a VAE on ``parts`` reconstructs, as columns of what it sees."""
    if parts == "all":
        return GROUPS
    columns = vae.PARTS[parts]
    name = next(g for g, s in GROUPS.items() if s == columns)
    return {name: slice(0, columns.stop - columns.start)}


def knn_accuracy(train_x, train_y, test_x, test_y, k: int = 5) -> float:
    mean, std = train_x.mean(0), train_x.std(0) + 1e-9
    a, b = (train_x - mean) / std, (test_x - mean) / std
    dist = ((b[:, None] - a[None]) ** 2).sum(-1)
    nearest = train_y[np.argsort(dist, axis=1)[:, :k]]
    votes = np.array([np.bincount(row, minlength=train_y.max() + 1).argmax() for row in nearest])
    return float((votes == test_y).mean())


def ridge_r2(train_x, train_y, test_x, test_y, alpha: float = 1e-2) -> float:
    mean, std = train_x.mean(0), train_x.std(0) + 1e-9
    a, b = (train_x - mean) / std, (test_x - mean) / std
    a1, b1 = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    w = np.linalg.solve(a1.T @ a1 + alpha * np.eye(a1.shape[1]), a1.T @ train_y)
    pred = b1 @ w
    return float(1 - ((pred - test_y) ** 2).sum() / ((test_y - test_y.mean()) ** 2).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-designs", type=int, default=64)
    parser.add_argument("--throws", type=int, default=16, help="throws per training design")
    parser.add_argument("--probe-designs", type=int, default=10)
    parser.add_argument("--probe-throws", type=int, default=40)
    parser.add_argument("--epochs", type=int, default=15)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument(
        "--beta", type=float, nargs="+", default=[1.0], help="KL weight(s); 1 is the paper's ELBO (docs/vae.md)"
    )
    parser.add_argument(
        "--parts", choices=tuple(vae.PARTS), default="all", help="which parts of each point the VAE sees (vae.parts)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="run folder (default runs/vae-<time>)")
    parser.add_argument(
        "--weighting",
        choices=tuple(UPDATES),
        default="likelihood",
        help="the VAE's loss (likelihood), or the earlier per-value average for comparison (average)",
    )
    parser.add_argument(
        "--json", default=None, help="also add the report's entries to this file (e.g. docs/vae_probes_cpu.json)"
    )
    args = parser.parse_args()
    if min(args.train_designs, args.throws, args.probe_designs, args.probe_throws, args.epochs, args.batch) < 1:
        parser.error("sizes must be >= 1")
    if min(args.beta) < 0 or len(set(args.beta)) < len(args.beta):
        parser.error("betas must be >= 0 and distinct")
    out = Path(args.out or f"runs/vae-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    out.mkdir(parents=True, exist_ok=False)
    physics = PhysicsConfig()
    start = time.perf_counter()

    rng = jax.random.PRNGKey(args.seed)
    k_design, k_throw, k_probe_design, k_probe_throw, k_init, k_train = jax.random.split(rng, 6)
    traj, mask, _, _ = collect(k_throw, sample_designs(k_design, args.train_designs), args.throws, physics)
    probe_designs = sample_designs(k_probe_design, args.probe_designs)
    p_traj, p_mask, p_design, p_summary = collect(k_probe_throw, probe_designs, args.probe_throws, physics)
    collected = time.perf_counter() - start
    print(f"collected {len(traj)} + {len(p_traj)} trajectories in {collected:.1f} s")

    # Probes: half of each design's throws to fit, half to test.
    rank = np.concatenate([np.arange((p_design == d).sum()) for d in np.unique(p_design)])
    is_test = np.empty(len(p_design), bool)
    is_test[np.argsort(p_design, kind="stable")] = rank % 2 == 1
    winglet = np.asarray(probe_designs.vertices[:, [vertex_index("C"), vertex_index("C'")], 2]).mean(axis=1)[p_design]

    def probe(feats) -> dict[str, float]:
        tr, te = ~is_test, is_test
        return {
            "knn_design_accuracy": knn_accuracy(feats[tr], p_design[tr], feats[te], p_design[te]),
            "winglet_r2": ridge_r2(feats[tr], winglet[tr], feats[te], winglet[te]),
        }

    summary_probe = probe(p_summary)
    reports = {}
    for beta in args.beta:
        run_start = time.perf_counter()
        folder = out if len(args.beta) == 1 else out / f"beta_{beta:g}"
        folder.mkdir(exist_ok=True)
        config = vae.VAEConfig(learning_rate=args.learning_rate, beta=beta, parts=args.parts)
        state = vae.init(k_init, jnp.asarray(traj), jnp.asarray(mask), config)
        state, history = train(state, traj, mask, k_train, config, args.epochs, args.batch, UPDATES[args.weighting])
        checkpoint.save(folder / "vae", state)

        # Held-out throws of new designs, in normalized units: per-group error, learned std, NLL, KL.
        x = state.normalizer(vae.select(jnp.asarray(p_traj), config))
        mean, recon_log_var, mu, log_var = vae.TrajectoryVAE(config).apply(
            {"params": state.params}, x, jnp.asarray(p_mask), jax.random.PRNGKey(1)
        )
        sq = (np.asarray(mean) - np.asarray(x)) ** 2 * p_mask[..., None]
        std = np.exp(0.5 * np.asarray(recon_log_var))
        mu = np.asarray(mu)
        groups = feature_groups(args.parts)
        heldout = {
            "mse": {g: float(sq[..., s].sum() / (p_mask.sum() * (s.stop - s.start))) for g, s in groups.items()},
            "recon_std": {g: float(np.sqrt((std[s] ** 2).mean())) for g, s in groups.items()},
            "nll_per_trajectory": float(vae.gaussian_nll(x, mean, recon_log_var, jnp.asarray(p_mask)).mean()),
            "kl_per_trajectory": float(vae.kl_divergence(jnp.asarray(mu), log_var).mean()),
            "active_latents": int((mu.var(axis=0) > 0.01).sum()),
        }
        latent = np.asarray(vae.encode(state, jnp.asarray(p_traj), jnp.asarray(p_mask), config)[0])
        probes = {"latent": probe(latent), "summary": summary_probe, "chance_accuracy": 1.0 / args.probe_designs}
        name = f"beta_{beta:g}" if args.weighting == "likelihood" else f"{args.weighting}_beta_{beta:g}"
        name = name if args.parts == "all" else f"{args.parts}_{name}"
        reports[name] = {
            "config": vars(args) | {"beta": beta, "vae": config.__dict__},
            "versions": versions(),
            "code": code_commit(),
            "device": str(jax.devices()[0].device_kind),
            "seconds": {"collect_all_betas": collected, "train_and_probe": time.perf_counter() - run_start},
            "train_trajectories": len(traj),
            "mean_valid_points": float(mask.sum(-1).mean()),
            "history": history,
            "heldout": heldout,
            "probes": probes,
        }
        if args.parts in ("all", "position"):  # the figure draws y and z, the first position columns
            figure(p_traj, p_mask, mean, state.normalizer, folder / "reconstructions.png")
        print(json.dumps({name: {"heldout": heldout, "probes": probes}}, indent=2))

    (out / "metrics.json").write_text(json.dumps(reports, indent=2))
    if args.json:
        path = Path(args.json)
        previous = json.loads(path.read_text()) if path.exists() else {}
        path.write_text(json.dumps(previous | reports, indent=2) + "\n")
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")


def figure(traj, mask, recon, normalizer, path: Path) -> None:
    """Height over distance of four held-out throws (black) beside their reconstructions (red)."""
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    raw = np.asarray(recon) * np.asarray(normalizer.std) + np.asarray(normalizer.mean)
    for ax, i in zip(axes, range(0, len(traj), max(1, len(traj) // 4))):
        m = mask[i]
        ax.plot(traj[i, m, 1], traj[i, m, 2], "k-", label="throw")
        ax.plot(raw[i, m, 1], raw[i, m, 2], "r--", label="reconstruction")
        ax.set_xlabel("y [m]")
        ax.set_ylabel("z [m]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()

"""Pretrain the trajectory VAE on simulated throws, then measure what its latents know.

1. Collect: random designs from the feasible ranges, each thrown with random launches (batched).
2. Train: Adam 1e-3, 15 epochs by default (the paper's setting), with a progress bar.
3. Save: parameters, optimizer state and feature normalization (orbax) under OUT/vae.
4. Report: reconstruction error per feature group and KL (OUT/metrics.json), a figure of
   trajectories beside their reconstructions (OUT/reconstructions.png), and probes on held-out
   throws of 10 new designs: k-nearest-neighbour design identification and a linear (ridge)
   prediction of the winglet height (mean C/C' z), each against the same probe on a trivial
   summary of the trajectory (landing x, y and flight time).

    python experiments/pretrain_vae.py                     # small CPU default
    python experiments/pretrain_vae.py --train-designs 1024 --throws 32 --batch 512   # GPU
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from tqdm import tqdm

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ppt import checkpoint, vae  # noqa: E402
from ppt.model import PhysicsConfig, build_fleet  # noqa: E402
from ppt.plane import sample_designs, vertex_index  # noqa: E402
from ppt.throw import ActionBounds, launch_from_action, throw  # noqa: E402
from ppt.versions import versions  # noqa: E402

GROUPS = {"position": slice(0, 3), "velocity": slice(3, 6), "quaternion": slice(6, 10)}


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
        "--beta", type=float, default=0.01, help="KL weight; at 1 the posterior collapses (docs/vae.md)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="run folder (default runs/vae-<time>)")
    args = parser.parse_args()
    if min(args.train_designs, args.throws, args.probe_designs, args.probe_throws, args.epochs, args.batch) < 1:
        parser.error("sizes must be >= 1")
    out = Path(args.out or f"runs/vae-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    out.mkdir(parents=True, exist_ok=False)
    config = vae.VAEConfig(learning_rate=args.learning_rate, beta=args.beta)
    physics = PhysicsConfig()
    start = time.perf_counter()

    rng = jax.random.PRNGKey(args.seed)
    k_design, k_throw, k_probe_design, k_probe_throw, k_init, k_train = jax.random.split(rng, 6)
    train_designs = sample_designs(k_design, args.train_designs)
    traj, mask, _, _ = collect(k_throw, train_designs, args.throws, physics)
    print(
        f"collected {len(traj)} trajectories from {args.train_designs} designs in {time.perf_counter() - start:.1f} s"
    )

    state = vae.init(k_init, jnp.asarray(traj), jnp.asarray(mask), config)
    step = jax.jit(lambda s, x, m, r: vae.update(s, x, m, r, config))
    batches = max(1, len(traj) // args.batch)
    history = []
    with tqdm(total=args.epochs * batches, desc="VAE", unit="step") as bar:
        for epoch in range(args.epochs):
            order = np.asarray(jax.random.permutation(jax.random.fold_in(k_train, epoch), len(traj)))
            for i in range(batches):
                idx = order[i * args.batch : (i + 1) * args.batch]
                state, metrics = step(
                    state,
                    jnp.asarray(traj[idx]),
                    jnp.asarray(mask[idx]),
                    jax.random.fold_in(k_train, 10_000 + epoch * batches + i),
                )
                bar.update()
            history.append({k: float(v) for k, v in metrics.items()} | {"epoch": epoch + 1})
            bar.set_postfix(loss=f"{history[-1]['loss']:.3f}", kl=f"{history[-1]['kl']:.3f}")
    checkpoint.save(out / "vae", state)

    # Reconstruction error per feature group, on held-out throws of new designs (normalized units).
    probe_designs = sample_designs(k_probe_design, args.probe_designs)
    p_traj, p_mask, p_design, p_summary = collect(k_probe_throw, probe_designs, args.probe_throws, physics)
    x = state.normalizer(jnp.asarray(p_traj))
    recon, mu, _ = vae.TrajectoryVAE(config).apply(
        {"params": state.params}, x, jnp.asarray(p_mask), jax.random.PRNGKey(1)
    )
    w = p_mask[..., None]
    errors = {
        g: float((((np.asarray(recon) - np.asarray(x)) ** 2 * w)[..., s]).sum() / (w.sum() * (s.stop - s.start)))
        for g, s in GROUPS.items()
    }
    latent = np.asarray(vae.encode(state, jnp.asarray(p_traj), jnp.asarray(p_mask), config)[0])

    # Probes: half of each design's throws to fit, half to test.
    rank = np.concatenate([np.arange((p_design == d).sum()) for d in np.unique(p_design)])
    order = np.argsort(p_design, kind="stable")
    is_test = np.empty(len(p_design), bool)
    is_test[order] = rank % 2 == 1
    winglet = np.asarray(probe_designs.vertices[:, [vertex_index("C"), vertex_index("C'")], 2]).mean(axis=1)[p_design]
    probes = {}
    for name, feats in (("latent", latent), ("summary", p_summary)):
        tr, te = ~is_test, is_test
        probes[name] = {
            "knn_design_accuracy": knn_accuracy(feats[tr], p_design[tr], feats[te], p_design[te]),
            "winglet_r2": ridge_r2(feats[tr], winglet[tr], feats[te], winglet[te]),
        }
    probes["chance_accuracy"] = 1.0 / args.probe_designs

    report = {
        "config": vars(args) | {"vae": config.__dict__},
        "versions": versions(),
        "device": str(jax.devices()[0].device_kind),
        "seconds": time.perf_counter() - start,
        "history": history,
        "heldout_reconstruction_mse": errors,
        "probes": probes,
    }
    (out / "metrics.json").write_text(json.dumps(report, indent=2))

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    raw_recon = np.asarray(recon) * np.asarray(state.normalizer.std) + np.asarray(state.normalizer.mean)
    for ax, i in zip(axes, range(0, len(p_traj), max(1, len(p_traj) // 4))):
        m = p_mask[i]
        ax.plot(p_traj[i, m, 1], p_traj[i, m, 2], "k-", label="throw")
        ax.plot(raw_recon[i, m, 1], raw_recon[i, m, 2], "r--", label="reconstruction")
        ax.set_xlabel("y [m]")
        ax.set_ylabel("z [m]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "reconstructions.png", dpi=100)
    print(
        json.dumps(
            {"heldout_reconstruction_mse": errors, "probes": probes, "seconds": round(report["seconds"], 1)}, indent=2
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

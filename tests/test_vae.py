import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import checkpoint, vae

CONFIG = vae.VAEConfig()


def _batch(rng, n=16, length=24):
    k1, k2 = jax.random.split(rng)
    t = jnp.linspace(0, 1, length)
    speed = jax.random.uniform(k1, (n, 1), minval=5, maxval=10)
    x = jnp.stack(
        [0 * t + 0 * speed, speed * t, 3 - 2 * t**2 + 0 * speed] + [jnp.sin(t * (i + 1)) * speed for i in range(7)], -1
    )
    lengths = jax.random.randint(k2, (n,), length // 2, length + 1)
    mask = jnp.arange(length)[None] < lengths[:, None]
    return x, mask


def test_shapes_and_latent_of_encode():
    x, mask = _batch(jax.random.PRNGKey(0))
    state = vae.init(jax.random.PRNGKey(1), x, mask, CONFIG)
    mu, log_var = jax.jit(vae.encode)(state, x, mask)
    assert mu.shape == (16, CONFIG.latent) and log_var.shape == (16, CONFIG.latent)
    assert np.all(np.isfinite(mu))


def test_padding_does_not_change_the_latent():
    x, mask = _batch(jax.random.PRNGKey(2))
    state = vae.init(jax.random.PRNGKey(3), x, mask, CONFIG)
    mu, log_var = vae.encode(state, x, mask)
    garbage = jax.random.normal(jax.random.PRNGKey(4), (x.shape[0], 40, x.shape[2])) * 100
    x_long = jnp.concatenate([jnp.where(mask[..., None], x, garbage[:, : x.shape[1]]), garbage], axis=1)
    mask_long = jnp.concatenate([mask, jnp.zeros((x.shape[0], 40), bool)], axis=1)
    mu2, log_var2 = vae.encode(state, x_long, mask_long)
    np.testing.assert_allclose(mu2, mu, atol=1e-5)
    np.testing.assert_allclose(log_var2, log_var, atol=1e-5)


def test_loss_decreases_on_a_small_batch():
    x, mask = _batch(jax.random.PRNGKey(5))
    state = vae.init(jax.random.PRNGKey(6), x, mask, CONFIG)
    step = jax.jit(vae.update)
    losses = []
    for i in range(150):
        state, metrics = step(state, x, mask, jax.random.PRNGKey(100 + i))
        losses.append(float(metrics["loss"]))
    assert np.mean(losses[-10:]) < 0.6 * np.mean(losses[:10])


def test_save_load_round_trip(tmp_path):
    x, mask = _batch(jax.random.PRNGKey(7))
    state = vae.init(jax.random.PRNGKey(8), x, mask, CONFIG)
    checkpoint.save(tmp_path / "vae", state)
    fresh = vae.init(jax.random.PRNGKey(9), x, mask, CONFIG)
    loaded = checkpoint.load(tmp_path / "vae", fresh)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(FileNotFoundError):
        checkpoint.load(tmp_path / "missing", fresh)
    with pytest.raises(FileExistsError):
        checkpoint.save(tmp_path / "vae", state)


def test_wrong_feature_size_is_a_clear_error():
    x, mask = _batch(jax.random.PRNGKey(10))
    state = vae.init(jax.random.PRNGKey(11), x, mask, CONFIG)
    with pytest.raises(ValueError, match="features per point"):
        vae.encode(state, x[..., :7], mask)
    with pytest.raises(ValueError, match="divisible"):
        vae.VAEConfig(hidden=15, heads=2)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    x, mask = _batch(jax.random.PRNGKey(12))
    state = vae.init(jax.random.PRNGKey(13), x, mask, CONFIG)
    path = checkpoint.save(tmp_path / "vae", state)
    for f in path.rglob("*"):
        if f.is_file():
            f.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load(path, state)

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt import checkpoint
from ppt.learn import vae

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
    losses, errors = [], []
    for i in range(150):
        state, metrics = step(state, x, mask, jax.random.PRNGKey(100 + i))
        losses.append(float(metrics["loss"]))
        errors.append(float(metrics["mse"]))
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    assert np.mean(errors[-10:]) < 0.6 * np.mean(errors[:10])


TINY = vae.VAEConfig(hidden=4, latent=2, parts="position")  # 3 numbers per point
_loss = jax.jit(vae.loss, static_argnums=5)
_forward = jax.jit(lambda params, x, mask, rng: vae.TrajectoryVAE(TINY).apply({"params": params}, x, mask, rng))


def _tiny_case():
    """Three trajectories of 5 points, the 3 position features, 5 / 3 / 1 valid; decoder variances
    moved off 1. ``init`` takes whole points; ``loss`` and the network read the 3 alike."""
    x = jax.random.normal(jax.random.PRNGKey(20), (3, 5, 3)) * 2 + 1
    mask = jnp.arange(5)[None] < jnp.array([5, 3, 1])[:, None]
    state = vae.init(jax.random.PRNGKey(21), jnp.pad(x, ((0, 0), (0, 0), (0, 7))), mask, TINY)
    params = {**state.params, "decoder": {**state.params["decoder"], "log_var": jnp.array([-1.0, 0.5, 2.0])}}
    return params, state.normalizer, x, mask


def _reference_loss(params, normalizer, x, mask, rng):
    """The negative beta-ELBO written out in numpy, point by point, from the network's outputs."""
    xn = np.asarray(normalizer(x), np.float64)
    mean, _, mu, log_var = (np.asarray(a, np.float64) for a in _forward(params, normalizer(x), mask, rng))
    var = np.exp(np.asarray(params["decoder"]["log_var"], np.float64)) + vae.MIN_RECON_STD**2
    total = []
    for i in range(x.shape[0]):
        nll = sum(
            0.5 * (xn[i, t, f] - mean[i, t, f]) ** 2 / var[f] + 0.5 * np.log(2 * np.pi * var[f])
            for t in range(x.shape[1])
            if mask[i, t]
            for f in range(x.shape[2])
        )
        kl = sum(0.5 * (np.exp(log_var[i, j]) + mu[i, j] ** 2 - 1 - log_var[i, j]) for j in range(TINY.latent))
        total.append(nll + TINY.beta * kl)
    return np.mean(total)


def test_loss_is_the_gaussian_nll_summed_over_valid_points_plus_kl():
    params, normalizer, x, mask = _tiny_case()
    rng = jax.random.PRNGKey(22)
    total, parts = _loss(params, normalizer, x, mask, rng, TINY)
    np.testing.assert_allclose(total, _reference_loss(params, normalizer, x, mask, rng), rtol=1e-5)
    np.testing.assert_allclose(total, parts["reconstruction"] + TINY.beta * parts["kl"], rtol=1e-6)
    # A padding point's value reaches neither the latent nor the likelihood.
    moved = x.at[1, 4].set(1e6).at[2, 1:].set(-1e6)
    total_moved, parts_moved = _loss(params, normalizer, moved, mask, rng, TINY)
    assert total_moved == total
    assert parts_moved == parts


def test_reconstruction_grows_with_the_number_of_valid_points():
    # Error 1 at every point under unit variance: 0.5 * (1 + log 2 pi) nats per valid value.
    x, mean, log_var = jnp.zeros((2, 8, 3)), jnp.ones((2, 8, 3)), jnp.zeros(3)
    mask = jnp.arange(8)[None] < jnp.array([4, 8])[:, None]
    nll = vae.gaussian_nll(x, mean, log_var, mask)
    np.testing.assert_allclose(nll, np.array([4, 8]) * 3 * 0.5 * (1 + np.log(2 * np.pi)), rtol=1e-6)


def test_beta_weights_the_kl():
    params, normalizer, x, mask = _tiny_case()
    rng = jax.random.PRNGKey(23)
    losses = {b: _loss(params, normalizer, x, mask, rng, dataclasses.replace(TINY, beta=b)) for b in (0.0, 0.5, 2.0)}
    kl = losses[0.0][1]["kl"]
    assert kl > 0
    np.testing.assert_allclose(losses[0.0][0], losses[0.0][1]["reconstruction"], rtol=1e-6)
    np.testing.assert_allclose(losses[2.0][0] - losses[0.5][0], 1.5 * kl, rtol=1e-5)
    for b in (0.5, 2.0):
        assert losses[b][1] == losses[0.0][1]


def test_learned_variance_is_the_maximum_likelihood_one():
    # With the decoder's variance at each feature's mean squared error the loss is flat in it.
    params, normalizer, x, mask = _tiny_case()
    rng = jax.random.PRNGKey(24)
    mean = _forward(params, normalizer(x), mask, rng)[0]
    err = np.asarray((mean - normalizer(x)) ** 2)[np.asarray(mask)].mean(0)
    free = jnp.log(err - vae.MIN_RECON_STD**2)
    params = {**params, "decoder": {**params["decoder"], "log_var": free}}
    grad = jax.jit(jax.grad(lambda p: vae.loss(p, normalizer, x, mask, rng, TINY)[0]))(params)["decoder"]["log_var"]
    np.testing.assert_allclose(grad, 0.0, atol=1e-5)
    _, parts = _loss(params, normalizer, x, mask, rng, TINY)
    np.testing.assert_allclose(parts["mse"], err.mean(), rtol=1e-5)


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
    with pytest.raises(ValueError, match="trajectories have 7 features per point, the VAE expects 10"):
        vae.encode(state, x[..., :7], mask)
    with pytest.raises(ValueError, match="divisible by the 2 attention heads"):
        vae.VAEConfig(hidden=15)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    x, mask = _batch(jax.random.PRNGKey(12))
    state = vae.init(jax.random.PRNGKey(13), x, mask, CONFIG)
    path = checkpoint.save(tmp_path / "vae", state)
    for f in path.rglob("*"):
        if f.is_file():
            f.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load(path, state)


@pytest.mark.parametrize("parts, columns", [("position", (0, 3)), ("velocity", (3, 6)), ("orientation", (6, 10))])
def test_parts_slice_what_the_vae_sees(parts, columns):
    # A VAE on one part gives the same latents (and loss) whatever the other columns hold, and
    # different ones when its own columns change; its layers are as wide as the part.
    config = dataclasses.replace(CONFIG, parts=parts)
    x, mask = _batch(jax.random.PRNGKey(5))
    state = vae.init(jax.random.PRNGKey(6), x, mask, config)
    own = np.zeros(10, bool)
    own[slice(*columns)] = True
    noise = jax.random.normal(jax.random.PRNGKey(7), x.shape) * 5
    others, mine = jnp.where(own, x, noise), jnp.where(own, noise, x)
    mu = np.asarray(vae.encode(state, x, mask, config)[0])
    np.testing.assert_array_equal(np.asarray(vae.encode(state, others, mask, config)[0]), mu)
    assert np.abs(np.asarray(vae.encode(state, mine, mask, config)[0]) - mu).max() > 1e-3
    loss = lambda t: vae.loss(state.params, state.normalizer, t, mask, jax.random.PRNGKey(8), config)[0]  # noqa: E731
    assert float(loss(others)) == float(loss(x))
    assert state.normalizer.mean.shape == (columns[1] - columns[0],) == (config.width,)
    np.testing.assert_allclose(state.normalizer.mean, vae.Normalizer.fit(x[..., slice(*columns)], mask).mean)


def test_all_parts_see_every_feature():
    x, mask = _batch(jax.random.PRNGKey(5))
    state = vae.init(jax.random.PRNGKey(6), x, mask, CONFIG)
    moved = x.at[..., 3:].add(1.0)  # velocity and orientation only
    assert np.abs(np.asarray(vae.encode(state, moved, mask)[0] - vae.encode(state, x, mask)[0])).max() > 1e-3


def test_sampled_latents_spread_as_the_encoders_variance():
    """z = mu + exp(log_var / 2) * eps: over many draws the latents the decoder receives have the
    encoder's mean and standard deviation exp(log_var / 2), per latent (std = exp(log_var), the
    variance's square root forgotten, would spread them e^-1 and e^1.5 times as far here)."""
    params, normalizer, x, mask = _tiny_case()
    # The encoder's log-variance pinned to -2 and 3 whatever the trajectory: kernel 0, bias the values.
    head = params["encoder"]["log_var"]
    log_var = jnp.array([-2.0, 3.0])
    params = {
        **params,
        "encoder": {**params["encoder"], "log_var": {"kernel": jnp.zeros_like(head["kernel"]), "bias": log_var}},
    }
    draws = 4000  # copies of the first trajectory, each with its own noise
    xs, masks = jnp.repeat(normalizer(x)[:1], draws, axis=0), jnp.repeat(mask[:1], draws, axis=0)
    seen = []

    def decoder_input(next_fun, args, kwargs, context):
        if isinstance(context.module, vae.Decoder) and context.method_name == "__call__":
            seen.append(args[0])
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(decoder_input):
        _, _, mu, encoded_log_var = vae.TrajectoryVAE(TINY).apply({"params": params}, xs, masks, jax.random.PRNGKey(25))
    (z,) = seen
    np.testing.assert_allclose(encoded_log_var, np.broadcast_to(log_var, (draws, 2)), rtol=1e-6)
    z, mu = np.asarray(z, np.float64), np.asarray(mu, np.float64)
    std = np.exp(0.5 * np.asarray(log_var, np.float64))
    np.testing.assert_allclose(mu, np.broadcast_to(mu[0], mu.shape), rtol=1e-5, atol=1e-6)  # one trajectory
    np.testing.assert_allclose(z.std(0), std, rtol=0.05)  # a draw's spread: 1 / sqrt(2 * 4000) = 1.1% per latent
    assert np.all(np.abs(z.mean(0) - mu[0]) < 4 * std / np.sqrt(draws)), (z.mean(0), mu[0], std)


def test_the_encoder_pools_the_mean_of_its_valid_points_features():
    """The vector the latent heads read is the mean of the last per-point layer over valid points
    only, one valid point included (its mean is that point's features)."""
    params, normalizer, x, mask = _tiny_case()  # 5, 3 and 1 valid points
    seen = {}

    def dense_io(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, nn.Dense) and context.method_name == "__call__":
            seen[context.module.name] = (args[0], out)
        return out

    with nn.intercept_methods(dense_io):
        vae.TrajectoryVAE(TINY).apply({"params": params}, normalizer(x), mask, method=vae.TrajectoryVAE.encode)
    per_point = np.maximum(np.asarray(seen["Dense_1"][1], np.float64), 0.0)  # relu of the last per-point layer
    pooled = np.asarray(seen["mu"][0], np.float64)
    m = np.asarray(mask)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(pooled[i], per_point[i][m[i]].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pooled[2], per_point[2, 0], rtol=1e-5, atol=1e-6)


def test_the_reported_mse_and_recon_std_are_per_valid_value():
    """``mse``: the squared error of the normalized features averaged over valid points and
    features (2 trajectories of 3 features here, so a count of either alone differs); ``recon_std``:
    the root mean of the decoder's variances."""
    params, normalizer, x, mask = _tiny_case()
    x, mask = x[:2], mask[:2]  # 5 and 3 valid points
    rng = jax.random.PRNGKey(26)
    _, parts = _loss(params, normalizer, x, mask, rng, TINY)
    mean = np.asarray(_forward(params, normalizer(x), mask, rng)[0], np.float64)
    error = (mean - np.asarray(normalizer(x), np.float64)) ** 2
    np.testing.assert_allclose(parts["mse"], error[np.asarray(mask)].mean(), rtol=1e-5)
    var = np.exp(np.asarray(params["decoder"]["log_var"], np.float64)) + vae.MIN_RECON_STD**2
    np.testing.assert_allclose(parts["recon_std"], np.sqrt(var.mean()), rtol=1e-5)


def test_a_mask_of_another_shape_is_a_clear_error():
    x, mask = _batch(jax.random.PRNGKey(10))
    state = vae.init(jax.random.PRNGKey(11), x, mask, CONFIG)
    with pytest.raises(ValueError, match=r"mask shape \(16, 23\) does not match trajectories \(16, 24\)"):
        vae.encode(state, x, mask[:, :23])


def test_the_positional_encoding_is_vaswanis():
    """PE(p, 2i) = sin(p / 10000^(2i / d)), PE(p, 2i + 1) = cos(p / 10000^(2i / d)), odd d included.
    Over 500 positions another base (9,999) moves the angles by up to 8e-4, float32's rounding by about 4e-6."""
    for length, dim in ((500, 6), (5, 3)):
        p, i = np.arange(length)[:, None], np.arange(dim)[None]
        angle = p / 10000.0 ** (2 * (i // 2) / dim)
        expected = np.where(i % 2 == 0, np.sin(angle), np.cos(angle))
        np.testing.assert_allclose(vae.sinusoidal_encoding(length, dim), expected, rtol=0, atol=1e-4)


def test_the_normalizer_is_each_features_mean_and_spread_over_valid_points():
    """Fitted on valid points only (padding holds garbage here), per feature: the mean and the
    standard deviation (+ 1e-3); applied, it centres and scales each feature by them."""
    x, mask = _batch(jax.random.PRNGKey(27))
    x = jnp.where(mask[..., None], x, 1e3)  # padding far off every feature's values
    norm = vae.Normalizer.fit(x, mask)
    valid = np.asarray(x, np.float64)[np.asarray(mask)]  # (valid points, 10)
    np.testing.assert_allclose(norm.mean, valid.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.std, valid.std(0) + 1e-3, rtol=1e-4, atol=1e-6)
    assert len(set(np.round(np.asarray(norm.std), 4))) > 5  # a spread of its own per feature
    scaled = np.asarray(norm(x), np.float64)[np.asarray(mask)]
    np.testing.assert_allclose(scaled, (valid - valid.mean(0)) / (valid.std(0) + 1e-3), rtol=1e-4, atol=1e-4)


def test_the_defaults_are_the_papers_and_the_bounds_are_where_they_say():
    """The paper's VAE: hidden 16, latent 8, Adam at 1e-3, beta 1. A size of 1 and a beta of 0 are
    allowed; a size of 0, a negative beta and a learning rate of 0 or less are refused."""
    assert (CONFIG.hidden, CONFIG.latent, CONFIG.learning_rate, CONFIG.beta) == (16, 8, 1e-3, 1.0)
    vae.VAEConfig(hidden=2, latent=1, beta=0.0)
    for bad, match in (({"latent": 0}, "latent must be >= 1"), ({"hidden": 0}, "hidden must be >= 1"),
                       ({"beta": -0.5}, "beta must be >= 0"), ({"learning_rate": 0.0}, "learning_rate must be > 0"),
                       ({"learning_rate": -0.5}, "learning_rate must be > 0")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            vae.VAEConfig(**bad)


def test_a_normalizer_of_one_valid_point_is_centred_on_it():
    x, mask = _batch(jax.random.PRNGKey(31), n=2)
    one = jnp.zeros_like(mask).at[0, 3].set(True)
    norm = vae.Normalizer.fit(x, one)
    np.testing.assert_allclose(norm.mean, x[0, 3], rtol=1e-6)
    np.testing.assert_allclose(norm.std, 1e-3, rtol=1e-6)


def test_a_normalizer_of_no_valid_point_is_finite():
    """A sample of empty history slots alone (no valid point) fits a finite normalizer: mean 0 and
    the floor's spread, not a division of zero by zero."""
    x, mask = _batch(jax.random.PRNGKey(37), n=2)
    norm = vae.Normalizer.fit(x, jnp.zeros_like(mask))
    np.testing.assert_array_equal(norm.mean, 0.0)
    np.testing.assert_allclose(norm.std, 1e-3, rtol=1e-6)


def test_a_throw_with_no_valid_point_encodes_and_scores_finitely():
    """An empty history slot's trajectory has no valid point: its latent and the loss's reported
    reconstruction error stay finite (no division by a count of zero)."""
    x, mask = _batch(jax.random.PRNGKey(32), n=4)
    state = vae.init(jax.random.PRNGKey(33), x, mask, CONFIG)
    empty = jnp.zeros_like(mask)
    mu, log_var = vae.encode(state, x, empty)
    assert np.all(np.isfinite(np.asarray(mu))) and np.all(np.isfinite(np.asarray(log_var)))
    _, parts = vae.loss(state.params, state.normalizer, x, empty, jax.random.PRNGKey(34), CONFIG)
    assert float(parts["mse"]) == 0.0 and np.isfinite(float(parts["reconstruction"]))


def test_leading_axes_are_a_batch_for_the_kl_and_the_decoder():
    """The agent encodes histories (envs, throws, T, F): the KL sums over the latents alone, and the
    decoder reads the path's length from the mask's last axis, whatever the axes before it."""
    key1, key2 = jax.random.split(jax.random.PRNGKey(33))
    mu, log_var = jax.random.normal(key1, (2, 3, CONFIG.latent)), jax.random.normal(key2, (2, 3, CONFIG.latent))
    kl = vae.kl_divergence(mu, log_var)
    by_hand = -0.5 * (1 + log_var - mu**2 - jnp.exp(log_var)).sum(-1)
    assert kl.shape == (2, 3)
    np.testing.assert_allclose(kl, by_hand, rtol=1e-6)
    x, mask = _batch(jax.random.PRNGKey(34), n=6)
    state = vae.init(jax.random.PRNGKey(35), x, mask, CONFIG)
    decoder = vae.Decoder(CONFIG)
    params = {"params": state.params["decoder"]}
    z = jax.random.normal(jax.random.PRNGKey(36), (6, CONFIG.latent))
    flat, _ = decoder.apply(params, z, mask)
    folded, _ = decoder.apply(params, z.reshape(2, 3, -1), mask.reshape(2, 3, -1))
    assert folded.shape == (2, 3, *flat.shape[1:])
    np.testing.assert_allclose(folded.reshape(flat.shape), flat, rtol=1e-5, atol=1e-6)

import jax.numpy as jnp
import numpy as np
import pytest

from ppt import checkpoint


def test_a_tree_with_empty_arrays_round_trips(tmp_path):
    """history = 0 leaves (N, 0) arrays in the train state; orbax cannot write zero-size arrays."""
    tree = {"history": jnp.zeros((5, 0), jnp.int32), "reward": jnp.arange(3.0), "nested": {"count": jnp.int32(7)}}
    checkpoint.save(tmp_path / "c", tree)
    back = checkpoint.load(tmp_path / "c", tree)
    assert back["history"].shape == (5, 0) and back["history"].dtype == jnp.int32
    np.testing.assert_array_equal(back["reward"], [0.0, 1.0, 2.0])
    assert int(back["nested"]["count"]) == 7
    with pytest.raises(checkpoint.MismatchError, match="reward is"):
        checkpoint.load(tmp_path / "c", {**tree, "reward": jnp.zeros(4)})

"""evade.engagement.simulate.shard_batch: a batch spread over the host's devices (one per core, asked
for by `import evade`), its values untouched; small, uneven or single-device batches left as they are."""

import evade  # noqa: F401  (one XLA host device per core, before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import simulate as sim


def _tree(batch):
    return {"per_engagement": jnp.arange(batch * 3, dtype=jnp.float64).reshape(batch, 3),
            "shared": jnp.array([1.0, 2.0]), "scalar": jnp.float64(7.0)}


def test_a_large_even_batch_is_split_over_every_device_and_shared_leaves_are_replicated():
    n = len(jax.devices())
    batch = sim.MIN_SHARD_PER_DEVICE * n  # the smallest batch that is split
    tree = _tree(batch)
    out = sim.shard_batch(tree, batch)
    for key in tree:
        np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(tree[key]))
    if n == 1:  # a no-op on one device (a 1-core machine)
        assert out["per_engagement"] is tree["per_engagement"]
        return
    split = out["per_engagement"].sharding
    assert len(split.device_set) == n and split.spec == jax.sharding.PartitionSpec("batch")
    shards = out["per_engagement"].addressable_shards
    assert sorted(s.data.shape[0] for s in shards) == [batch // n] * n
    for key in ("shared", "scalar"):
        assert out[key].sharding.is_fully_replicated and len(out[key].sharding.device_set) == n


def test_small_uneven_batches_are_left_on_one_device():
    """Below MIN_SHARD_PER_DEVICE engagements per device, or a batch the devices do not divide, the
    tree comes back as it was (the same arrays)."""
    n = len(jax.devices())
    for batch in (sim.MIN_SHARD_PER_DEVICE * n - n, sim.MIN_SHARD_PER_DEVICE * n + 1):
        tree = _tree(batch)
        out = sim.shard_batch(tree, batch)
        assert all(out[k] is tree[k] for k in tree), batch


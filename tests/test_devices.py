"""Host buffers the CPU devices share: a frozen tree, the primitive table and intersect's rays
reach the devices without copies (``jaxrt.devices.host_empty``, ``replicate``, ``split``)."""

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt import devices
from jaxrt.devices import HOST_ALIGN, host_empty, host_full

pytestmark = pytest.mark.skipif(devices.platform() != "cpu", reason="CPU devices only")


def pointers(x: jax.Array) -> list[int]:
    return [s.data.unsafe_buffer_pointer() for s in x.addressable_shards]


@pytest.mark.parametrize("shape", [0, 1, 7, (3, 5), (1000, 16), (2, 3, 4097)])
@pytest.mark.parametrize("dtype", [np.float32, np.int32, np.int64, np.uint8])
def test_host_arrays_are_aligned_and_shaped(shape, dtype):
    a = host_empty(shape, dtype)
    b = host_full(shape, 3, dtype)
    z = host_full(shape, 0, dtype)  # zeroed by the allocator
    want = (shape,) if isinstance(shape, int) else shape
    for x in (a, b, z):
        assert x.shape == want and x.dtype == dtype and x.flags.c_contiguous
        assert x.size == 0 or x.ctypes.data % HOST_ALIGN == 0
    assert (b == 3).all() and (z == 0).all()


@pytest.fixture(scope="module")
def accel():
    rng = np.random.default_rng(3)
    c = rng.uniform(-5, 5, (300, 3))
    scene = jaxrt.Scene.build(spheres=np.c_[c, np.full(300, 0.3)], lights=[[0, 0, 20]])
    return jaxrt.build(scene, "kd")


def test_a_frozen_tree_is_replicated_without_copies(accel):
    # Every array the traversal reads: one buffer, shared by every device.
    before = {k: v.unsafe_buffer_pointer() for k, v in accel.tree._asdict().items() if v.size}
    rep = devices.replicate((accel.tree, accel.prims.rows))
    for name, ptr in before.items():
        x = getattr(rep[0], name)
        assert len(x.addressable_shards) == devices.count()
        assert pointers(x) == [ptr] * devices.count(), name
        np.testing.assert_array_equal(np.asarray(x), np.asarray(getattr(accel.tree, name)))
    assert pointers(rep[1]) == [accel.prims.rows.unsafe_buffer_pointer()] * devices.count()


def test_replicating_unaligned_host_arrays_copies_once():
    a = host_empty(40001, np.int32)[1:]  # 4 bytes past an aligned buffer
    a[:] = np.arange(40000)
    rep = devices.replicate(a)
    ptrs = pointers(rep)
    assert len(set(ptrs)) == 1 and ptrs[0] != a.ctypes.data  # one aligned copy for all
    for shard in rep.addressable_shards:
        np.testing.assert_array_equal(np.asarray(shard.data), a)
    a[0] = -7  # the caller's array stays its own
    assert int(rep[0]) == 0


def test_split_aligned_host_arrays_are_shared_in_parts():
    n_dev = devices.count()
    a = host_empty((n_dev, 4096), np.float32)
    a[:] = np.arange(a.size, dtype=np.float32).reshape(a.shape)
    parts = devices.split(a)
    assert pointers(parts) == [a.ctypes.data + d * 4096 * 4 for d in range(n_dev)]
    np.testing.assert_array_equal(np.asarray(parts), a)


def test_aligned_host_arrays_reach_a_cpu_device_without_a_copy():
    # What freeze and pack_primitives rely on: XLA-CPU adopts an aligned buffer as it is.
    from jaxrt.tree import pack_nodes

    a = host_full((1 << 16, 6), 1.5, np.float32)
    assert jax.device_put(a).unsafe_buffer_pointer() == a.ctypes.data
    n = 1000
    nodes = pack_nodes(np.full(n, -1), np.zeros(n), np.zeros(n), np.ones(n))
    assert nodes.ctypes.data % HOST_ALIGN == 0 and (nodes[:, 3] == 1).all()

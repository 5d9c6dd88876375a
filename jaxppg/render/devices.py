"""Rendering on several devices: a 1-D mesh over them, the placement of a render's arrays on
it, and the merge of the devices' films.

The mesh's one axis, ``paths``, runs over the devices of every process (`jaxppg.distributed`),
process by process. A launch of the path tracer (m samples per pixel of one tile, keyed by
its launch number: `jaxppg.render.tiles.launch_key`) runs on one device; a step of the
render runs N consecutive launches at once, device d taking launch ``first + d`` (its path
ids are the launch's: the launch number is the device's offset in the render's stream of
paths), so N devices trace the very paths of one device, only N launches at a time. The
inputs that every device reads (the scene, the SD-tree) are replicated; each device keeps
a film of its own (a leading axis of length N, sharded), merged once at the end.

Films merge as the per-launch statistics do (`jaxppg.render.film`, Chan et al.): with
n = Σ n_d and x̄ = Σ n_d x̄_d / n,

    M2 = Σ_d (M2_d + n_d (x̄_d − x̄)²),

two sums over the devices (``psum``); the merged film is the same on every device.
"""
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..errors import JaxppgError
from . import film as film_ops

AXIS = "paths"


def check_devices(devices):
    """``devices``: None (every local device) or a whole number from 1 to the local count."""
    available = jax.local_device_count()
    if devices is None:
        return available
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or not 1 <= devices <= available:
        raise JaxppgError(f"devices={devices!r}: expected a whole number from 1 to {available} "
                          f"(the {jax.default_backend()} devices of this process)")
    return int(devices)


def mesh(devices=None):
    """The 1-D mesh over ``devices`` local devices of each process (default: all of them),
    or None for a single device (the render is then today's one-device program)."""
    count = check_devices(devices)
    chosen = [d for p in range(jax.process_count())
              for d in [dev for dev in jax.devices() if dev.process_index == p][:count]]
    return None if len(chosen) == 1 else Mesh(np.array(chosen), (AXIS,))


def size(the_mesh) -> int:
    """Devices in the mesh (1 for None)."""
    return 1 if the_mesh is None else the_mesh.size


def _put(the_mesh, value, spec):
    value = np.asarray(value)
    sharding = NamedSharding(the_mesh, spec)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def replicated(the_mesh, tree):
    """``tree`` (a pytree of arrays, the same in every process) on every device of the mesh."""
    return jax.tree.map(lambda a: _put(the_mesh, a, P()), tree)


def per_device(the_mesh, tree):
    """One copy of ``tree`` per device: every leaf gets a leading axis of length N, sharded."""
    n = the_mesh.size
    return jax.tree.map(lambda a: _put(the_mesh, np.broadcast_to(np.asarray(a), (n,) + np.shape(a)),
                                       P(AXIS)), tree)


def local(tree):
    """Inside `shard_map`: a device's own slice of a `per_device` pytree (leading axis dropped)."""
    return jax.tree.map(lambda a: a[0], tree)


def stacked(tree):
    """Inside `shard_map`: a device's pytree as its slice of a `per_device` one."""
    return jax.tree.map(lambda a: a[None], tree)


def merge_films(film: film_ops.Film) -> film_ops.Film:
    """Inside `shard_map`: the devices' films as one (the same on every device)."""
    n_d = film.samples.astype(jnp.float32)
    n = jax.lax.psum(n_d, AXIS)
    share = n_d / jnp.maximum(n, 1.0)
    mean = jax.lax.psum(film.mean * share, AXIS)
    delta = film.mean - mean
    m2 = jax.lax.psum(film.m2 + delta * delta * n_d, AXIS)
    return film_ops.Film(mean=mean, m2=m2, samples=jax.lax.psum(film.samples, AXIS),
                         rejected=jax.lax.psum(film.rejected, AXIS))


def on_mesh(the_mesh, fn, in_specs, out_specs):
    """``fn`` run on every device of the mesh (`jax.shard_map`); ``in_specs``/``out_specs``
    name each argument's and result's placement: `SHARED` (replicated) or `SPLIT` (per device)."""
    return jax.shard_map(fn, mesh=the_mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


SHARED, SPLIT = P(), P(AXIS)


def fetch(array) -> np.ndarray:
    """A replicated global array as a numpy array (read from this process's first copy, so
    that it works when the mesh spans processes)."""
    if isinstance(array, jax.Array) and not array.is_fully_addressable:
        return np.asarray(array.addressable_data(0))
    return np.asarray(array)


def gather_lanes(tree):
    """Inside `shard_map`: every device's arrays concatenated along their last axis, in
    device order (the same on every device)."""
    return jax.tree.map(lambda a: jax.lax.all_gather(a, AXIS, axis=a.ndim - 1, tiled=True), tree)


def first_device(tree):
    """Inside `shard_map`: device 0's ``tree`` on every device (a ``psum`` of it and zeros;
    typed keys travel as their data)."""
    first = jax.lax.axis_index(AXIS) == 0

    def one(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(a)), impl=jax.random.key_impl(a))
        if a.dtype == jnp.bool_:
            return jax.lax.psum(jnp.where(first, a, False).astype(jnp.int32), AXIS) > 0
        return jax.lax.psum(jnp.where(first, a, jnp.zeros_like(a)), AXIS)
    return jax.tree.map(one, tree)


def split_array(the_mesh, values):
    """``values [N]`` (numpy), element d on device d."""
    return _put(the_mesh, values, SPLIT)


def shapes_like(shapes, like):
    """``shapes`` (`jax.eval_shape` output) with the sharding of the first array of ``like``
    (for lowering a function that takes them on the same devices)."""
    sharding = getattr(jax.tree.leaves(like)[0], "sharding", None)
    if sharding is None or not isinstance(sharding, NamedSharding):
        return shapes
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)

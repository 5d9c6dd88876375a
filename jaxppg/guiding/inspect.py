"""Looking at an SD-tree on the host: ``.npz`` save/load, one leaf's distribution as an image, stats."""
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import JaxppgError
from . import alpha
from .directions import from_square
from .sdtree import DTreePool, SDTree, pdf

_POOL_FIELDS = DTreePool._fields
_TREE_FIELDS = tuple(f for f in SDTree._fields if f not in ("sampling", "building", "payload"))


def save(tree, path):
    """Write every array of ``tree`` (payload leaves in flattening order) to ``path`` (.npz)."""
    arrays = {f: np.asarray(getattr(tree, f)) for f in _TREE_FIELDS}
    for name in ("sampling", "building"):
        pool = getattr(tree, name)
        arrays.update({f"{name}.{f}": np.asarray(getattr(pool, f)) for f in _POOL_FIELDS})
    for i, a in enumerate(jax.tree.leaves(tree.payload)):
        arrays[f"payload.{i}"] = np.asarray(a)
    np.savez_compressed(path, **arrays)


def load(path, payload_like=None):
    """Read a tree written by :func:`save`; ``payload_like`` gives the payload's pytree
    structure (default: the α learner's, :class:`~jaxppg.guiding.alpha.LeafState`)."""
    with np.load(path) as z:
        missing = [k for k in _TREE_FIELDS + tuple(f"{name}.{f}" for name in ("sampling", "building")
                                                   for f in _POOL_FIELDS) if k not in z.files]
        if missing:
            raise JaxppgError(f"{path}: not an SD-tree saved by this version (no {', '.join(missing)})")
        fields = {f: jnp.asarray(z[f]) for f in _TREE_FIELDS}
        pools = {name: DTreePool(*(jnp.asarray(z[f"{name}.{f}"]) for f in _POOL_FIELDS))
                 for name in ("sampling", "building")}
        leaves = [jnp.asarray(z[f"payload.{i}"])
                  for i in range(sum(k.startswith("payload.") for k in z.files))]
    s_cap = fields["s_child"].shape[0]
    like = alpha.new_leaf_state(1) if payload_like is None else payload_like
    treedef = jax.tree.structure(like)
    if treedef.num_leaves != len(leaves):
        raise JaxppgError(f"{path}: payload has {len(leaves)} arrays, the given structure "
                          f"{treedef.num_leaves}")
    payload = jax.tree.unflatten(treedef, leaves)
    if any(a.shape[0] != s_cap for a in leaves):
        raise JaxppgError(f"{path}: payload arrays need leading dimension {s_cap}")
    return SDTree(**fields, **pools, payload=payload)


def leaf_image(tree, leaf, resolution=128):
    """The sampling density of spatial leaf ``leaf`` per steradian on a ``resolution``² grid of
    the (u, v) square, pixel centres; row index = v, column index = u (numpy ``[res, res]``)."""
    c = (np.arange(resolution, dtype=np.float32) + 0.5) / resolution
    u, v = np.meshgrid(c, c)
    w = from_square(jnp.asarray(np.stack([u.ravel(), v.ravel()])))
    leaves = jnp.full((w.shape[1],), leaf, jnp.int32)
    return np.asarray(pdf(tree, leaves, w)).reshape(resolution, resolution)


def _subtree_stats(pool):
    """Per node: nodes in its subtree and the deepest depth below it (host, numpy)."""
    depth, up = np.asarray(pool.depth), np.asarray(pool.up)
    count = int(pool.count)
    nodes = np.ones(count, np.int64)
    deepest = depth[:count].astype(np.int64)
    for lvl in range(int(deepest.max(initial=1)), 1, -1):
        at = np.nonzero(depth[:count] == lvl)[0]
        par = up[at] >> 2
        np.add.at(nodes, par, nodes[at])
        np.maximum.at(deepest, par, deepest[at])
    return nodes, deepest


def nbytes(tree):
    """Bytes of all arrays of ``tree`` (its capacity)."""
    return int(sum(np.asarray(a).nbytes for a in jax.tree.leaves(tree)))


def stats(tree):
    """A dict: leaves, spatial depths, sampling D-tree nodes and depths per leaf, bytes."""
    s_child, s_depth = np.asarray(tree.s_child), np.asarray(tree.s_depth)
    s_count = int(tree.s_count)
    leaves = np.nonzero(s_child[:s_count] < 0)[0]
    nodes, deepest = _subtree_stats(tree.sampling)
    roots = np.asarray(tree.samp_root)[leaves]
    per_leaf, leaf_depth = nodes[roots], deepest[roots]
    s_cap, d_cap = s_child.shape[0], tree.sampling.child.shape[0]
    pool_bytes = sum(np.asarray(getattr(tree.sampling, f)).nbytes for f in _POOL_FIELDS)
    spatial_bytes = nbytes(tree) - 2 * pool_bytes
    used = (spatial_bytes * s_count / s_cap
            + pool_bytes * (int(tree.sampling.count) + int(tree.building.count)) / d_cap)
    return {
        "leaves": int(leaves.size), "spatial_nodes": s_count, "spatial_capacity": s_cap,
        "spatial_depth_max": int(s_depth[leaves].max()), "spatial_depth_mean": float(s_depth[leaves].mean()),
        "sampling_dir_nodes": int(tree.sampling.count), "building_dir_nodes": int(tree.building.count),
        "dir_capacity": d_cap,
        "nodes_per_leaf_mean": float(per_leaf.mean()), "nodes_per_leaf_max": int(per_leaf.max()),
        "dir_depth_mean": float(leaf_depth.mean()), "dir_depth_max": int(leaf_depth.max()),
        "bytes_capacity": nbytes(tree), "bytes_used": int(used),
        "bytes_per_leaf": float(used / max(leaves.size, 1)),
    }

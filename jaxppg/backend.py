"""The choices made for one XLA backend, in one place: each is a function the algorithm calls
(`once`, `take`, `running_count`, `search_sorted`, `sincos_2pi`, `atan2`, `hit_record`) with
the plain JAX operation as its meaning, and on the CPU backend the form that XLA's CPU code
generation rewards there; and the chunk sizes (`TRACE_CHUNK`, `SPLAT_CHUNK`).

On the CPU (the measurements are in docs/performance.md):
- `once`: a fusion barrier (a conditional that is always true): XLA on CPU fuses a producer
  into every consumer and recomputes it there;
- `take`: short tables read by selects, longer ones row by row (CPU gathers of ``[K, T]``
  columns leave strided layouts);
- `running_count`: a prefix count by popcounts of 32-lane words (``cumsum`` lowers to a
  costly reduce-window);
- `search_sorted`: a short cdf searched by comparing with every entry in one fused pass (a
  binary search is a loop of gathers);
- `sincos_2pi`, `atan2`: polynomials (XLA's CPU sin, cos and atan2 cost 4–30 ns);
- `hit_record`: a ray's closest hit ``(t, prim)`` carried through traversal as one complex64
  (with two carried arrays XLA CPU fuses the triangle test into both consumers and computes
  it twice).

Elsewhere (GPU, TPU) each is the plain operation (``once`` the identity: a conditional there
may cost a device-to-host sync per call), until a measurement on that backend says
otherwise. ``JAXPPG_PLAIN`` (a comma-separated list of these names, or ``all``) turns
choices off on the CPU too, read when a program is traced: the tests compare the two forms.
The scheduling choices (`once`, `take`, `running_count`, `search_sorted`, `hit_record`) give
the same numbers either way;
the polynomials differ from XLA's functions in the last bits.
"""
import os

import jax
import jax.numpy as jnp

from .errors import JaxppgError

CHOICES = ("once", "take", "running_count", "search_sorted", "sincos_2pi", "atan2", "hit_record")

# Sizes chosen on the CPU (docs/performance.md) and used on every backend until a measurement
# there says otherwise: lanes per traced chunk of a compacted wavefront (a chunk's arrays stay
# in a core's cache) and records per chunk of a splat.
TRACE_CHUNK = 1 << 14
SPLAT_CHUNK = 1 << 16


def plain(choice: str) -> bool:
    """Whether ``choice`` (one of `CHOICES`) is the plain JAX operation in programs traced now:
    off the CPU backend, or named in ``JAXPPG_PLAIN``."""
    named = {c.strip() for c in os.environ.get("JAXPPG_PLAIN", "").split(",") if c.strip()}
    unknown = named - set(CHOICES) - {"all"}
    if unknown:
        raise JaxppgError(f"JAXPPG_PLAIN={os.environ['JAXPPG_PLAIN']!r}: {', '.join(sorted(unknown))} "
                          f"is not one of {', '.join(CHOICES)} or all")
    return jax.default_backend() != "cpu" or choice in named or "all" in named


def once(fn, *args):
    """``fn(*args)``, computed once into buffers before any consumer runs (`_once_by_cond`)."""
    return fn(*args) if plain("once") else _once_by_cond(fn, *args)


def take(table, index):
    """``table[..., index]`` for a ``[T]`` or ``[K, T]`` table and ``index`` in [0, T) (past
    the end: the last entry; `_take_by_rows`)."""
    if plain("take"):
        return jnp.take(table, jnp.minimum(index, table.shape[-1] - 1), axis=-1)
    return _take_by_rows(table, index)


def running_count(mask):
    """Inclusive running count ``c[i] = Σ_{j ≤ i} mask[j]`` (int32 ``[N]``) of a bool ``[N]``
    (`_running_count_by_words`)."""
    if plain("running_count"):
        return jnp.cumsum(mask, dtype=jnp.int32)
    return _running_count_by_words(mask)


def sincos_2pi(u):
    """``(cos 2πu, sin 2πu)`` for ``u`` in [0, 1] (`_sincos_2pi_polynomial`)."""
    if plain("sincos_2pi"):
        return jnp.cos(2.0 * jnp.pi * u), jnp.sin(2.0 * jnp.pi * u)
    return _sincos_2pi_polynomial(u)


def atan2(y, x):
    """``atan2(y, x)`` in [−π, π], ``atan2(0, 0) = 0`` (`_atan2_polynomial`)."""
    if plain("atan2"):
        return jnp.arctan2(y, x)
    return _atan2_polynomial(y, x)


COMPARE_ALL = 32   # cdfs up to this long are searched by comparing with every entry


def search_sorted(cdf, u):
    """Index of the first entry of the inclusive cdf ``[K]`` above each ``u``, clamped to
    [0, K): ``searchsorted(cdf, u, side="right")``, on the CPU by all K comparisons at once
    when K ≤ `COMPARE_ALL`."""
    short = cdf.shape[0] <= COMPARE_ALL and not plain("search_sorted")
    index = jnp.searchsorted(cdf, u, side="right", method="compare_all" if short else "scan")
    return jnp.clip(index, 0, cdf.shape[0] - 1)


def hit_record(t, prim):
    """A ray's closest hit so far, ``t`` and ``prim`` (int32, below 2^24), as one value for a
    loop to carry: the pair, or on the CPU one complex64 ``t + i prim``. `hit_t` and
    `hit_fields` read either form; `jax.tree.map` selects and indexes both."""
    if plain("hit_record"):
        return t, prim
    return jax.lax.complex(t, prim.astype(jnp.float32))


def hit_t(record):
    """The distance ``t`` of a `hit_record`."""
    return record[0] if isinstance(record, tuple) else jnp.real(record)


def hit_fields(record):
    """``(t, prim)`` of a `hit_record`."""
    return record if isinstance(record, tuple) else (jnp.real(record), jnp.imag(record).astype(jnp.int32))


SELECT_MAX = 8   # tables up to this long are read by selects, not gathers


def _take_by_rows(table, index):
    """``table[..., index]`` for a ``[T]`` or ``[K, T]`` table and ``index`` in [0, T) (past
    the end: the last entry), gathered row by row: XLA on CPU gathers ``[K, T]`` columns as
    ``[N, K]`` and leaves the result in a transposed layout, which makes every consumer of
    the ``[K, N]`` value strided (measured 2x slower than K ``[N]`` gathers; a flat ``[K, N]``
    gather of ``k T + index``, 2x too). A table of at most `SELECT_MAX` entries is read by a
    chain of selects instead, fused into one pass (a gather costs ~2.4 ns per index on CPU)."""
    if table.shape[-1] <= SELECT_MAX:
        entry = lambda i: table[..., i].reshape(table.shape[:-1] + (1,) * index.ndim)
        value = jnp.broadcast_to(entry(0), table.shape[:-1] + index.shape)
        for i in range(1, table.shape[-1]):
            value = jnp.where(index >= i, entry(i), value)
        return value
    if table.ndim == 1:
        return table[index]
    return jnp.stack([row[index] for row in table])


WORD = 32   # lanes per bit word of `running_count`


def _running_count_by_words(mask):
    """Inclusive running count ``c[i] = Σ_{j ≤ i} mask[j]`` (int32 ``[N]``) of a bool ``[N]``.

    By 32-lane words: a word's bits are its lanes, so c[i] = (lanes set in the words before
    i's) + popcount(i's word masked to bits 0..i mod 32). Only the per-word counts need a
    running sum, done as running sums within rows of `WORD` words (unrolled adds) plus one
    over the row totals: ~8x cheaper on XLA's CPU backend than ``jnp.cumsum`` over 2^17 lanes,
    whose reduce-window costs ~13 ns per lane."""
    n = mask.shape[0]
    bit = jnp.arange(WORD, dtype=jnp.uint32)
    word = jnp.sum(jnp.pad(mask, (0, (-n) % WORD)).reshape(-1, WORD).astype(jnp.uint32) << bit,
                   axis=1, dtype=jnp.uint32)
    per_word = jax.lax.population_count(word).astype(jnp.int32)
    before = _running_sum(per_word) - per_word
    upto = ~(jnp.uint32(0xFFFFFFFE) << bit)              # bits 0..j set
    within = jax.lax.population_count(word[:, None] & upto[None, :]).astype(jnp.int32)
    return (before[:, None] + within).reshape(-1)[:n]


def _running_sum(x):
    """Inclusive running sum of int32 ``[W]``: unrolled within rows of `WORD`, then across them."""
    w = x.shape[0]
    rows = jnp.pad(x, (0, (-w) % WORD)).reshape(-1, WORD)
    columns = [rows[:, 0]]
    for j in range(1, WORD):
        columns.append(columns[-1] + rows[:, j])
    within = jnp.stack(columns, axis=1)
    totals = within[:, -1]
    return (within + (jnp.cumsum(totals) - totals)[:, None]).reshape(-1)[:w]


def _sincos_2pi_polynomial(u):
    """``(cos 2πu, sin 2πu)`` for ``u`` in [0, 1], as vectorisable polynomials (XLA's CPU
    sin and cos cost ~4 ns each): with q = round(4u) and x = (4u − q) π/2 ∈ [−π/4, π/4],
    Taylor series to x⁹ / x⁸ (error < 3e-8), rotated by q quarter turns."""
    q = jnp.round(4.0 * u)
    x = (4.0 * u - q) * (0.5 * jnp.pi)
    x2 = x * x
    sin_x = x * (1.0 + x2 * (-1.0 / 6 + x2 * (1.0 / 120 + x2 * (-1.0 / 5040 + x2 / 362880))))
    cos_x = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24 + x2 * (-1.0 / 720 + x2 / 40320)))
    k = q.astype(jnp.int32) & 3
    swap = (k & 1) == 1
    c = jnp.where(swap, sin_x, cos_x)
    s = jnp.where(swap, cos_x, sin_x)
    return jnp.where((k == 1) | (k == 2), -c, c), jnp.where(k >= 2, -s, s)


_TAN_PI_12 = 2.0 - 3.0 ** 0.5
_SQRT3 = 3.0 ** 0.5


def _atan2_polynomial(y, x):
    """``atan2(y, x)`` in [−π, π] as a vectorisable polynomial (XLA's CPU atan2 costs ~30 ns).

    With a = min(|x|, |y|) / max(|x|, |y|) ∈ [0, 1]: for a > tan(π/12),
    atan a = π/6 + atan b with b = (√3 a − 1) / (a + √3), so |b| ≤ tan(π/12) either way and
    the Taylor series of atan b to b¹¹ is exact to float32 (truncation < 3e-9); then the octant.
    ``atan2(0, 0) = 0``."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = jnp.where(big > 0, small / jnp.where(big > 0, big, 1.0), 0.0)
    reduced = a > _TAN_PI_12
    b = jnp.where(reduced, (_SQRT3 * a - 1.0) / (a + _SQRT3), a)
    b2 = b * b
    r = b * (1.0 + b2 * (-1.0 / 3 + b2 * (1.0 / 5 + b2 * (-1.0 / 7 + b2 * (1.0 / 9 - b2 / 11)))))
    r = jnp.where(reduced, jnp.pi / 6 + r, r)
    r = jnp.where(ay > ax, 0.5 * jnp.pi - r, r)
    r = jnp.where(x < 0, jnp.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _once_by_cond(fn, *args):
    """``fn(*args)``, computed once into buffers before any consumer runs.

    XLA on CPU fuses a producer into every consumer and recomputes it there (and drops
    ``lax.optimization_barrier``), which multiplies the cost of long element-wise chains such
    as intersection → surface → BSDF (measured 4x on a whole bounce). A conditional is a
    fusion boundary: ``fn`` runs as its taken branch, under the predicate
    ``(bits | 1) != 0`` of the first argument element, which is always true but
    cannot be folded by the compiler (the zeros branch never runs). Computing inside the
    branch, rather than passing finished values through it, avoids copying them.
    """
    leaves = [x for x in jax.tree.leaves(args) if jnp.size(x) > 0]
    if not leaves:
        return fn(*args)
    first = jnp.ravel(leaves[0])[0]
    bits = jax.lax.bitcast_convert_type(jnp.asarray(first, jnp.float32), jnp.uint32)
    shapes = jax.eval_shape(fn, *args)
    return jax.lax.cond((bits | 1) != 0, fn,
                        lambda *_: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
                        *args)

"""α = sigmoid(θ) learning: autodiff equals the closed-form gradient; Adam finds the KL optimum."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, optimize

from jaxppg.guiding import alpha


def closed_form_gradient(theta, s, loss):
    """docs/algorithm.md §7.4 in float64: per leaf, Σ w_i g_i / Σ w_i + 0.01 θ with
    g_i = −(F/q)(p_b − p_g)/p_final · α(1 − α)  (kl)  or  −F²/(q p_final²)(p_b − p_g) α(1 − α)  (var)."""
    theta = np.asarray(theta, np.float64)
    leaf = np.asarray(s.leaf)
    w, f, q, pb, pg = (np.asarray(v, np.float64) for v in (s.weight, s.product, s.sample_pdf, s.p_bsdf, s.p_guide))
    a = 1 / (1 + np.exp(-theta[leaf]))
    da = a * (1 - a)
    p = a * pb + (1 - a) * pg
    ok = (f > 0) & (q > 0) & (w > 0) & (np.maximum(pb, pg) > 0) & (p > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = -(f / q) * (pb - pg) / p * da if loss == "kl" else -(f * f) / (q * p * p) * (pb - pg) * da
    g = np.where(ok, g, 0.0)
    out = np.zeros_like(theta)
    for l in range(theta.size):
        m = (leaf == l) & ok
        if m.any():
            out[l] = np.sum(w[m] * g[m]) / np.sum(w[m]) + 0.01 * theta[l]
    return out


def samples(leaf, weight, product, sample_pdf, p_bsdf, p_guide):
    return alpha.SelectionSamples(*(jnp.asarray(v, dt) for v, dt in (
        (leaf, jnp.int32), (weight, jnp.float32), (product, jnp.float32), (sample_pdf, jnp.float32),
        (p_bsdf, jnp.float32), (p_guide, jnp.float32))))


def random_case(seed, n=400, leaves=7):
    rng = np.random.default_rng(seed)
    theta = rng.normal(0, 3, leaves)
    return theta, samples(rng.integers(0, leaves, n), rng.choice([0.5, 1.0], n),
                          rng.exponential(1, n) * (rng.random(n) > 0.2), rng.exponential(1, n) + 1e-3,
                          rng.exponential(1, n), rng.exponential(1, n))


ADVERSARIAL = {
    # θ at and near the clamp (α rounds to 0 or 1 in float32), p_guide = 0, p_bsdf = 0,
    # huge F, tiny q, both densities zero, F = 0
    "kl": (np.array([20.0, -20.0, 15.0, -15.0, 0.0, 3.0]),
           samples([0, 1, 2, 3, 4, 4, 5, 5, 5], [1] * 9,
                   [1.0, 2.0, 1e20, 1.0, 3.0, 1.0, 5.0, 0.0, 1.0],
                   [1.0, 1.0, 1.0, 1e-20, 2.0, 1.0, 1.0, 1.0, 1.0],
                   [0.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0, 2.0, 1.0],
                   [0.0, 3.0, 1.0, 0.1, 4.0, 0.0, 0.5, 1.0, 0.0])),
    "var": (np.array([20.0, -20.0, 15.0, -15.0, 0.0, 3.0]),
            samples([0, 1, 2, 3, 4, 4, 5, 5, 5], [1] * 9,
                    [1.0, 2.0, 1e12, 1.0, 3.0, 1.0, 5.0, 0.0, 1.0],
                    [1.0, 1.0, 1.0, 1e-12, 2.0, 1.0, 1.0, 1.0, 1.0],
                    [0.5, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0, 2.0, 1.0],
                    [0.0, 3.0, 1.0, 0.1, 4.0, 0.0, 0.5, 1.0, 0.0])),
}


def assert_gradient_matches(theta, s, loss):
    got = np.asarray(jax.grad(alpha.objective)(jnp.asarray(theta, jnp.float32), s, loss), np.float64)
    want = closed_form_gradient(np.float32(theta), s, loss)
    assert np.all(np.isfinite(got))
    scale = np.maximum(np.abs(want), 1e-30)
    assert np.all(np.abs(got - want) <= 2e-4 * scale + 1e-6 * np.abs(0.01 * theta)), (got, want)


@pytest.mark.parametrize("loss", ["kl", "var"])
@pytest.mark.parametrize("seed", range(3))
def test_autodiff_gradient_equals_closed_form_random(loss, seed):
    assert_gradient_matches(*random_case(seed), loss)


@pytest.mark.parametrize("loss", ["kl", "var"])
def test_autodiff_gradient_equals_closed_form_adversarial(loss):
    theta, s = ADVERSARIAL[loss]
    assert_gradient_matches(theta, s, loss)
    # at the clamp the gradient is tiny but not lost to rounding: α(1 − α) ≈ 2e-9
    g = np.asarray(jax.grad(alpha.objective)(jnp.asarray(theta, jnp.float32), s, loss))
    assert g[0] != 0.01 * 20.0 and g[1] != -0.01 * 20.0


@pytest.mark.parametrize("loss", ["kl", "var"])
def test_surrogate_finite_difference(loss):
    theta, s = random_case(11, n=50, leaves=3)
    theta = jnp.asarray(theta, jnp.float32)
    g = np.asarray(jax.grad(alpha.objective)(theta, s, loss))
    h = 1e-2
    for l in range(3):
        e = jnp.zeros(3).at[l].set(h)
        fd = (alpha.objective(theta + e, s, loss) - alpha.objective(theta - e, s, loss)) / (2 * h)
        assert abs(float(fd) - g[l]) < 1e-2 * max(abs(g[l]), 1e-2), (l, float(fd), g[l])


def kl_optimum(a):
    """α minimising KL(p_ideal ‖ α·1 + (1 − α)·2x) + 0.005 θ² on [0, 1], p_ideal = a + (1 − a)·2x."""
    def cost(theta):
        al = 1 / (1 + np.exp(-theta))
        kl = integrate.quad(lambda x: (a + (1 - a) * 2 * x) * np.log((a + (1 - a) * 2 * x) /
                                                                      (al + (1 - al) * 2 * x)), 0, 1)[0]
        return kl + 0.005 * theta ** 2
    return 1 / (1 + np.exp(-optimize.minimize_scalar(cost, bounds=(-10, 10), method="bounded").x))


def test_adam_converges_to_kl_optimal_alpha_and_untouched_leaf_stays():
    """Leaf 0 and 1: p_bsdf = 1 and p_guide = 2x on [0, 1], target F ∝ a + (1 − a)·2x with
    a = 0.3 and 0.8; directions drawn from the current mixture. Leaf 2 never gets a record."""
    targets = jnp.array([0.3, 0.8])
    batch, steps = 128, 3000

    def one_step(carry, key):
        theta, state = carry
        k_leaf, k_pick, k_x = jax.random.split(key, 3)
        leaf = jax.random.randint(k_leaf, (batch,), 0, 2)
        a = alpha.selection_probability(theta[leaf])
        u = jax.random.uniform(k_x, (batch,))
        x = jnp.where(jax.random.uniform(k_pick, (batch,)) < a, u, jnp.sqrt(u))
        pb, pg = jnp.ones(batch), 2 * x
        q = a * pb + (1 - a) * pg
        f = targets[leaf] + (1 - targets[leaf]) * 2 * x
        theta, state, _ = alpha.step(theta, state, alpha.SelectionSamples(leaf, jnp.ones(batch), f, q, pb, pg), "kl")
        return (theta, state), alpha.selection_probability(theta)

    init = (jnp.zeros(3), alpha.init_state(3))
    (theta, state), history = jax.lax.scan(one_step, init, jax.random.split(jax.random.key(0), steps))
    learned = np.asarray(history[-1000:]).mean(axis=0)
    for leaf, a in enumerate([0.3, 0.8]):
        assert abs(learned[leaf] - kl_optimum(a)) < 0.03, (leaf, learned[leaf], kl_optimum(a))
    assert float(theta[2]) == 0.0
    assert int(state[0].count[2]) == 0 and float(state[0].mu[2]) == 0.0 and float(state[0].nu[2]) == 0.0
    assert int(state[0].count[0]) > 0


def test_clamped_and_non_finite_inputs_never_produce_nan():
    theta = jnp.array([19.999, -19.999])
    s = samples([0, 1, 0], [1, 1, 1], [1e30, np.inf, np.nan], [1e-30, 1.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0])
    new_theta, state, trained = alpha.step(theta, alpha.init_state(2), s, "kl")
    assert np.all(np.isfinite(np.asarray(new_theta))) and np.all(np.abs(np.asarray(new_theta)) <= 20.0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state))


def _synthetic_batch(key, theta, target, batch):
    """Records of leaf 0: directions from the current mixture of p_bsdf = 1 and p_guide = 2x
    on [0, 1], target F = a + (1 − a)·2x."""
    k_pick, k_x = jax.random.split(key)
    a = alpha.selection_probability(theta[0])
    u = jax.random.uniform(k_x, (batch,))
    x = jnp.where(jax.random.uniform(k_pick, (batch,)) < a, u, jnp.sqrt(u))
    pb, pg = jnp.ones(batch), 2 * x
    return alpha.SelectionSamples(jnp.zeros(batch, jnp.int32), jnp.ones(batch), target + (1 - target) * 2 * x,
                                  a * pb + (1 - a) * pg, pb, pg)


def test_vectorised_training_converges_per_sample_like_the_sequential_reference():
    """The reference trains record by record, drawing each direction with the latest α;
    `train` on passes of 128 records (directions drawn with the pass's α) must follow the
    same α(samples) curve, while one plain step per pass (the naive vectorisation) lags far
    behind. Averaged over 8 seeds so the curves' noise is well under the tolerance."""
    target, passes, per_pass = 0.1, 12, 128

    def sequential(key):
        def one(state, k):
            state = alpha.train(state, _synthetic_batch(k, state.theta, target, 1), "kl")
            return state, state.theta[0]
        _, thetas = jax.lax.scan(one, alpha.new_leaf_state(1), jax.random.split(key, passes * per_pass))
        return alpha.selection_probability(thetas[per_pass - 1::per_pass])

    def vectorised(key, reference_cadence):
        def one(state, k):
            batch = _synthetic_batch(k, state.theta, target, per_pass)
            if reference_cadence:
                state = alpha.train(state, batch, "kl")
            else:
                theta, adam, _ = alpha.step(state.theta, state.adam, batch, "kl")
                state = state._replace(theta=theta, adam=adam)
            return state, state.theta[0]
        _, thetas = jax.lax.scan(one, alpha.new_leaf_state(1), jax.random.split(key, passes))
        return alpha.selection_probability(thetas)

    keys = jax.random.split(jax.random.key(5), 8)
    ref = np.asarray(jax.vmap(sequential)(keys)).mean(axis=0)
    ours = np.asarray(jax.vmap(lambda k: vectorised(k, True))(keys)).mean(axis=0)
    naive = np.asarray(jax.vmap(lambda k: vectorised(k, False))(keys)).mean(axis=0)
    assert ref[-1] < 0.3                      # the reference has largely converged from 0.5
    assert np.max(np.abs(ours - ref)) < 0.05, (ours, ref)
    assert np.min(np.abs(naive - ref)[3:]) > 0.15, (naive, ref)


def reference_cadence(state, s, loss="kl"):
    """The reference's optimiser record by record, in float64: each usable record adds w·g
    (g: its closed-form gradient + 0.01 θ) and w to its leaf's pending sums; once the pending
    weight exceeds 1, one Adam step (β = 0.9, 0.999, ε = 1e-8, lr 0.01; θ clamped to ±20)
    on Σ w·g / Σ w, and the sums restart from 0. ``state``: (θ, steps, m, v, Σ w·g, Σ w)."""
    theta, steps, m, v, pending_g, pending_w = (np.array(a, np.float64) for a in state)
    fields = [np.asarray(a) for a in s]
    for i in range(len(fields[0])):
        one = samples(*(np.asarray(f[i:i + 1]) for f in fields))
        l, w = int(fields[0][i]), float(fields[1][i])
        if not bool(alpha.usable(one)[0]):
            continue
        g = closed_form_gradient(theta, one, loss)[l]
        pending_g[l] += w * g
        pending_w[l] += w
        if pending_w[l] > 1:
            g = pending_g[l] / pending_w[l]
            steps[l] += 1
            m[l] = 0.9 * m[l] + 0.1 * g
            v[l] = 0.999 * v[l] + 0.001 * g * g
            update = 0.01 * (m[l] / (1 - 0.9 ** steps[l])) / (np.sqrt(v[l] / (1 - 0.999 ** steps[l])) + 1e-8)
            theta[l] = np.clip(theta[l] - update, -20, 20)
            pending_g[l] = pending_w[l] = 0.0
    return theta, steps, m, v, pending_g, pending_w


def as_tuple(state):
    """(θ, steps, m, v, Σ w·g, Σ w) of a `LeafState`, as numpy arrays."""
    adam = state.adam[0]
    return tuple(np.asarray(a) for a in (state.theta, adam.count, adam.mu, adam.nu,
                                         state.pending_gradient, state.pending_weight))


def test_train_steps_once_per_batch_of_weight_above_one():
    """By hand: weight-1 records step every second record, weight-½ every third; what is
    left pending carries over to the next batch; a record with F = 0 does not count."""
    leaf = np.array([0, 2, 2, 0, 2, 3, 3, 0, 2, 4, 4, 4, 5, 5])
    weight = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1, .5, .5, .5, .5, .5])
    product = np.array([1, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1.0])     # one record of leaf 2 has F = 0
    n = len(leaf)
    state = alpha.train(alpha.new_leaf_state(6), samples(leaf, weight, product, np.ones(n),
                                                         np.full(n, 0.5), np.full(n, 2.0)), "kl")
    np.testing.assert_array_equal(np.asarray(state.adam[0].count), [1, 0, 1, 1, 1, 0])
    np.testing.assert_array_equal(np.asarray(state.pending_weight), [1, 0, 1, 0, 0, 1])
    # the guide explains these records better (p_guide > p_bsdf), so α falls; leaves 1 and 5 stay
    theta = np.asarray(state.theta)
    assert theta[1] == 0.0 and theta[5] == 0.0 and np.all(theta[[0, 2, 3, 4]] < 0)
    # one more record for leaves 0 (weight 1), 5 (¼) and 1 (1): 0 and 5 complete a batch
    # (pending 2 and 1.25), 1 does not (exactly 1 is not above 1)
    again = alpha.train(state, samples([0, 5, 1], [1, 0.25, 1], [1, 1, 1], [1, 1, 1], [0.5] * 3, [2] * 3), "kl")
    np.testing.assert_array_equal(np.asarray(again.adam[0].count), [2, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(again.pending_weight), [0, 1, 1, 0, 0, 0])


@pytest.mark.parametrize("num_leaves,n,sliced", [(4, 11, False), (3 * alpha.SLOTS + 5, 400, False),
                                                (3 * alpha.SLOTS + 5, 400, True)])   # one group, several
def test_train_follows_the_reference_cadence_record_by_record(num_leaves, n, sliced, monkeypatch):
    """Two batches in turn (what is pending carries over), records of weights ½, 1 and
    random ones in [0.3, 2], some unusable: θ, step counts, moments and pending sums as the
    reference's optimiser (`reference_cadence`) has them."""
    if sliced:
        monkeypatch.setattr(alpha, "TRAIN_SLICE", 64)      # 7 slices trained in turn
    rng = np.random.default_rng(7)
    leaf = np.concatenate([[0, 2, 2, 0, 2, 3, 3, 0, 2, 3, 0], rng.integers(2, num_leaves, n - 11)])
    weight = np.where(rng.random(n) < 0.5, rng.choice([0.5, 1.0], n), rng.uniform(0.3, 2, n))
    s = samples(leaf, weight, rng.uniform(0, 3, n) * (rng.random(n) > 0.1), rng.uniform(0.1, 2, n),
                rng.uniform(0, 2, n), rng.uniform(0, 2, n))
    halves = [jax.tree.map(lambda a: a[:n // 2], s), jax.tree.map(lambda a: a[n // 2:], s)]
    state, ref = alpha.new_leaf_state(num_leaves), as_tuple(alpha.new_leaf_state(num_leaves))
    for half in halves:
        state, ref = alpha.train(state, half, "kl"), reference_cadence(ref, half)
    ours = as_tuple(state)
    np.testing.assert_array_equal(ours[1], ref[1])                     # step counts
    for got, want in zip(ours[:1] + ours[2:], ref[:1] + ref[2:]):       # θ, moments, pending
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6)
    assert ours[0][1] == 0.0 and np.all(ours[0][[0, 2, 3]] != 0.0)


@pytest.mark.parametrize("n,num_keys", [(56_377, 4096), (8192, 1 << 20)])   # packed sort, fallback
def test_records_are_ordered_by_leaf_stably(n, num_keys):
    key = np.random.default_rng(1).integers(0, min(num_keys, 300), n).astype(np.int32)
    order = np.asarray(alpha._stable_order(jnp.asarray(key), num_keys))
    np.testing.assert_array_equal(order, np.argsort(key, kind="stable"))

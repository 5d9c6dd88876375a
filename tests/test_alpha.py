"""α = sigmoid(θ) learning: autodiff equals the closed-form gradient; Adam finds the KL optimum."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, optimize

from jaxppg.guiding import alpha


def closed_form_gradient(theta, s, loss):
    """PPG-SPEC §5 in float64: per leaf, Σ w_i g_i / Σ w_i + 0.01 θ with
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
    """The reference steps once per record, drawing each direction with the latest α; `train`
    on passes of 128 records (directions drawn with the pass's α) must follow the same
    α(samples) curve, while one plain step per pass (the naive vectorisation) lags far
    behind. Averaged over 8 seeds so the curves' noise is well under the tolerance."""
    target, passes, per_pass = 0.1, 6, 128

    def sequential(key):
        def one(carry, k):
            theta, state = carry
            theta, state, _ = alpha.step(theta, state, _synthetic_batch(k, theta, target, 1), "kl")
            return (theta, state), theta[0]
        _, thetas = jax.lax.scan(one, (jnp.zeros(1), alpha.init_state(1)),
                                 jax.random.split(key, passes * per_pass))
        return alpha.selection_probability(thetas[per_pass - 1::per_pass])

    def vectorised(key, per_record):
        def one(carry, k):
            theta, state = carry
            batch = _synthetic_batch(k, theta, target, per_pass)
            if per_record:
                theta, state = alpha.train(theta, state, batch, "kl")
            else:
                theta, state, _ = alpha.step(theta, state, batch, "kl")
            return (theta, state), theta[0]
        _, thetas = jax.lax.scan(one, (jnp.zeros(1), alpha.init_state(1)), jax.random.split(key, passes))
        return alpha.selection_probability(thetas)

    keys = jax.random.split(jax.random.key(5), 8)
    ref = np.asarray(jax.vmap(sequential)(keys)).mean(axis=0)
    ours = np.asarray(jax.vmap(lambda k: vectorised(k, True))(keys)).mean(axis=0)
    naive = np.asarray(jax.vmap(lambda k: vectorised(k, False))(keys)).mean(axis=0)
    assert ref[-1] < 0.3                      # the reference has largely converged from 0.5
    assert np.max(np.abs(ours - ref)) < 0.05, (ours, ref)
    assert np.min(np.abs(naive - ref)[2:]) > 0.15, (naive, ref)


def test_train_steps_each_leaf_once_per_usable_record():
    leaf = np.array([0, 2, 2, 0, 2, 3, 3, 0, 2])
    product = np.array([1, 1, 1, 1, 0, 1, 1, 1, 1.0])     # one record of leaf 2 has F = 0
    s = samples(leaf, np.ones(9), product, np.ones(9), np.full(9, 0.5), np.full(9, 2.0))
    theta, state = alpha.train(jnp.zeros(4), alpha.init_state(4), s, "kl")
    np.testing.assert_array_equal(np.asarray(state[0].count), [3, 0, 3, 2])
    # the guide explains these records better (p_guide > p_bsdf), so α falls; leaf 1 is untouched
    assert float(theta[1]) == 0.0 and float(theta[0]) < 0 and float(theta[3]) < 0


@pytest.mark.parametrize("num_leaves,n,sliced", [(4, 11, False), (3 * alpha.SLOTS + 5, 400, False),
                                                (3 * alpha.SLOTS + 5, 400, True)])   # one group, several
def test_train_equals_one_step_per_record_in_record_order(num_leaves, n, sliced, monkeypatch):
    if sliced:
        monkeypatch.setattr(alpha, "TRAIN_SLICE", 64)      # 7 slices trained in turn
    rng = np.random.default_rng(7)
    leaf = np.concatenate([[0, 2, 2, 0, 2, 3, 3, 0, 2, 3, 0], rng.integers(2, num_leaves, n - 11)])
    s = samples(leaf, rng.uniform(0.5, 2, n), rng.uniform(0, 3, n), rng.uniform(0.1, 2, n),
                rng.uniform(0, 2, n), rng.uniform(0, 2, n))
    theta, state = alpha.train(jnp.zeros(num_leaves), alpha.init_state(num_leaves), s, "kl")
    ref_theta, ref_state = jnp.zeros(num_leaves), alpha.init_state(num_leaves)
    step = jax.jit(alpha.step, static_argnames="loss")
    for i in range(n):
        one = jax.tree.map(lambda a: a[i:i + 1], s)
        ref_theta, ref_state, _ = step(ref_theta, ref_state, one, loss="kl")
    np.testing.assert_allclose(np.asarray(theta), np.asarray(ref_theta), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(state[0].count), np.asarray(ref_state[0].count))
    assert float(theta[1]) == 0.0 and np.all(np.asarray(theta)[[0, 2, 3]] != 0.0)


@pytest.mark.parametrize("n,num_keys", [(56_377, 4096), (8192, 1 << 20)])   # packed sort, fallback
def test_records_are_ordered_by_leaf_stably(n, num_keys):
    key = np.random.default_rng(1).integers(0, min(num_keys, 300), n).astype(np.int32)
    order = np.asarray(alpha._stable_order(jnp.asarray(key), num_keys))
    np.testing.assert_array_equal(order, np.argsort(key, kind="stable"))

"""The iteration schedule of the guided integrator (docs/algorithm.md §8).

Iteration k renders 2^k passes. With an spp budget of P = ⌈budget / sppPerPass⌉ passes, an
iteration takes min(remaining, 2^k), except that when what would remain afterwards is less
than twice this iteration, it takes all that remains and is the final one (so the final
iteration always holds at least half of the budget).
"""
import math


def passes_per_iteration(budget_spp: int, spp_per_pass: int) -> list:
    """Passes of each iteration for an spp budget, e.g. 64 spp at 1 spp/pass →
    [1, 2, 4, 8, 16, 33]."""
    remaining = -(-int(budget_spp) // int(spp_per_pass))
    schedule, k = [], 0
    while remaining > 0:
        passes = min(remaining, 2 ** k)
        if remaining - passes < 2 * passes:
            passes = remaining
        schedule.append(passes)
        remaining -= passes
        k += 1
    return schedule


def stop_learning(variances, passes, remaining_passes) -> bool:
    """``automatic`` combination: stop doubling when continuing is predicted to be worse.

    If learning stops after iteration k, the final image is rendered with k's distribution
    over the remaining R_k passes: its variance ≈ σ_k² / R_k. Stopping one iteration earlier
    would have given σ_{k−1}² / (R_k + N_k). When the former is larger, the last iteration's
    learning did not pay for its samples, and the next iteration is made the final one.
    A σ² of 0 or inf is unknown (a black image before a small light is found, or fewer than
    2 spp; `combine.combination_weights` gives such an iteration no weight): no decision is
    taken on it, and learning goes on.
    """
    if len(variances) < 2 or remaining_passes <= 0:
        return False
    before, now = variances[-2], variances[-1]
    if not all(0 < v < math.inf for v in (before, now)):
        return False
    return now / remaining_passes > before / (remaining_passes + passes[-1])

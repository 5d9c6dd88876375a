"""A one-line progress bar (spp done, spp/s, ETA) on a terminal; silent otherwise."""
import sys
import time


class Progress:
    def __init__(self, total_spp=None, budget_seconds=None, stream=None, enabled=None):
        self.total = total_spp
        self.budget = budget_seconds
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.perf_counter()

    def update(self, done_spp):
        if not self.enabled:
            return
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        rate = done_spp / elapsed
        if self.total:
            fraction = done_spp / self.total
            eta = (self.total - done_spp) / rate if rate > 0 else float("inf")
            label = f"{done_spp}/{self.total} spp"
        else:
            fraction = min(elapsed / self.budget, 1.0)
            eta = max(self.budget - elapsed, 0.0)
            label = f"{done_spp} spp"
        bar = "#" * int(30 * fraction) + "." * (30 - int(30 * fraction))
        self.stream.write(f"\r[{bar}] {label}  {rate:.1f} spp/s  ETA {eta:.0f}s ")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

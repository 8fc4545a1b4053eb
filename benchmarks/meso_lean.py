"""The fastest plain numpy we could write for the mesoscopic model's default rule (open
boundary, r = 1, merge_gap = 0, stress = onset + Delta / 2), batched over lattices: the
speed reference of `benchmarks/meso.py`.

How it is tuned (each measured on the benchmark's 1024 x 128 batch, one core):
* every buffer is allocated once and reused (`out=` on every ufunc), so a step allocates
  nothing;
* the fresh numbers come from numpy's PCG64 straight into a float32 buffer
  (`Generator.random(out=...)`), the fastest generator numpy has;
* the neighbourhood is three ORs of shifted views (no prefix sums), the refresh one
  `np.copyto(where=)`;
* the band count counts the starts of runs (a failed site whose left neighbour is not)
  with one AND-NOT and one sum, the spanning cluster fixed per lattice after;
* the comparison `mu < onset + Delta` and `mu == onset` on broadcast columns.
`tests/test_meso.py` checks it against the plain reference (tests/reference/meso_numpy.py)
record for record on the same numbers.
"""

import numpy as np


class LeanMeso:
    """A batch of B lattices of L sites, stepped in place.

    Args:
      mu: `[B, L]` float32 initial friction coefficients (copied).
      delta: `[B]` Delta of each lattice.
      rng: a numpy Generator for the fresh numbers (None: draw none; `step` takes them).
    """

    def __init__(self, mu, delta, rng=None):
        self.mu = np.array(mu, dtype=np.float32)
        B, L = self.mu.shape
        self.delta = np.asarray(delta, np.float32).reshape(B, 1)
        self.half_delta = (np.float32(0.5) * self.delta[:, 0])
        self.rng = rng
        self.onset = np.empty((B, 1), np.float32)
        self.level = np.empty((B, 1), np.float32)
        self.failed = np.empty((B, L), bool)
        self.tie = np.empty((B, L), bool)
        self.refresh = np.empty((B, L), bool)
        self.starts = np.empty((B, L - 1), bool)
        self.fresh = np.empty((B, L), np.float32)

    def step(self, fresh=None):
        """One step of every lattice. Returns (stress [B], n_failed [B], n_sb [B])."""
        mu, failed, refresh = self.mu, self.failed, self.refresh
        np.minimum.reduce(mu, axis=1, keepdims=True, out=self.onset)
        np.add(self.onset, self.delta, out=self.level)
        np.less(mu, self.level, out=failed)
        np.equal(mu, self.onset, out=self.tie)
        np.logical_or(failed, self.tie, out=failed)
        np.copyto(refresh, failed)
        np.logical_or(refresh[:, 1:], failed[:, :-1], out=refresh[:, 1:])
        np.logical_or(refresh[:, :-1], failed[:, 1:], out=refresh[:, :-1])
        if fresh is None:
            self.rng.random(out=self.fresh, dtype=np.float32)
            fresh = self.fresh
        np.copyto(mu, fresh, where=refresh)
        np.greater(failed[:, 1:], failed[:, :-1], out=self.starts)  # failed, left intact
        n_sb = self.starts.sum(axis=1) + failed[:, 0]
        n_failed = failed.sum(axis=1)
        n_sb[n_failed == failed.shape[1]] = 0  # one cluster spanning the lattice
        return self.onset[:, 0] + self.half_delta, n_failed, n_sb

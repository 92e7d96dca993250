"""The per-iteration metrics of mjtestbed.runtime.metrics against their plain definitions."""

import numpy as np
import pytest

from mjtestbed.runtime.metrics import consensus_error


@pytest.mark.parametrize("n_robots", [1, 2, 3, 16])
def test_consensus_error_has_the_bits_of_the_mean_norm_over_pairs(n_robots):
    # all pairs in one call (np.vecdot), each norm as np.linalg.norm takes it: bit for bit
    rng = np.random.default_rng(n_robots)
    for _ in range(20):
        estimates = 10.0 ** rng.uniform(-6, 3, (n_robots, 25)) * rng.choice([-1.0, 1.0], (n_robots, 25))
        pairs = [np.linalg.norm(estimates[i] - estimates[j]) for i in range(n_robots) for j in range(i + 1, n_robots)]
        assert consensus_error(estimates) == (float(np.mean(pairs)) if pairs else 0.0)

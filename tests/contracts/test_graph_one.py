"""fixed_graph_one (one sample, from its present agents) is fixed_graph, bit for bit."""

from __future__ import annotations

import pytest
import torch

from satp.contracts.graph import fixed_graph, fixed_graph_one


@pytest.mark.parametrize("V", [120, 16])  # V > 25: cdist's matmul form; V <= 25: the direct form
@pytest.mark.parametrize("empty_self_loops", [True, False])
def test_one_sample_graph_equals_the_batched_graph(V, empty_self_loops):
    g = torch.Generator().manual_seed(V)
    for trial in range(400):
        n = int(torch.randint(0, V + 1, (1,), generator=g))
        present = torch.zeros(1, V, dtype=torch.bool)
        present[0, torch.randperm(V, generator=g)[:n]] = True
        # agents up to 500 m from the origin and clustered, so pairs land near the 20 m radius
        pos = torch.rand(1, V, 2, generator=g) * 45 + torch.rand(1, 1, 2, generator=g) * 500
        want = fixed_graph(pos, present, 20.0, 2, empty_self_loops)
        got = fixed_graph_one(pos, present, 20.0, 2, empty_self_loops)
        assert torch.equal(got, want), (trial, n)

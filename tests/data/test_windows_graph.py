"""satp.contracts.graph.fixed_graph against a brute-force pairwise-distance + BFS hop computation."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import torch

from satp.contracts.graph import fixed_graph


def brute_graph(pos: np.ndarray, present: np.ndarray, radius: float, max_hop: int,
                empty_self_loops: bool = True) -> np.ndarray:
    """(K, V, V) with plain Python loops: neighbours by distance, BFS hops, 1/deg(column).

    Every slot, empty or not, is at hop 0 from itself when ``empty_self_loops`` (GRIP++)."""
    V = len(pos)
    nbr = [[j for j in range(V) if present[i] and present[j]
            and math.dist(pos[i], pos[j]) < radius] for i in range(V)]
    hop = [[None] * V for _ in range(V)]
    for s in range(V):
        if not present[s]:
            if empty_self_loops:
                hop[s][s] = 0
            continue
        hop[s][s] = 0
        q = deque([s])
        while q:
            u = q.popleft()
            for w in nbr[u]:
                if hop[s][w] is None:
                    hop[s][w] = hop[s][u] + 1
                    q.append(w)
    deg = [sum(1 for i in range(V) if hop[i][j] is not None and hop[i][j] <= max_hop) for j in range(V)]
    out = np.zeros((max_hop + 1, V, V))
    for i in range(V):
        for j in range(V):
            h = hop[i][j]
            if h is not None and h <= max_hop:
                out[h, i, j] = 1.0 / deg[j]
    return out


def _scene(rng, V, radius, spread):
    """Random positions whose pair distances are not within 1e-3 m of the radius (float32 safe)."""
    while True:
        pos = rng.uniform(-spread, spread, size=(V, 2))
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        if not (np.abs(d - radius) < 1e-3).any():
            return pos


@pytest.mark.parametrize("seed", range(6))
def test_fixed_graph_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    B, V, radius = 3, int(rng.integers(5, 30)), float(rng.choice([5.0, 10.0, 20.0]))
    max_hop = int(rng.integers(1, 4))
    pos = np.stack([_scene(rng, V, radius, spread=float(rng.uniform(10, 60))) for _ in range(B)])
    present = rng.random((B, V)) < 0.8
    got = fixed_graph(torch.from_numpy(pos), torch.from_numpy(present), radius, max_hop).numpy()
    assert got.shape == (B, max_hop + 1, V, V) and got.dtype == np.float32
    for b in range(B):
        np.testing.assert_allclose(got[b], brute_graph(pos[b], present[b], radius, max_hop), atol=1e-6)


def test_fixed_graph_chain_hops():
    # agents on a line 8 m apart, radius 10: hop(i, j) = |i - j|
    pos = torch.tensor([[[8.0 * i, 0.0] for i in range(5)]])
    present = torch.tensor([[True, True, True, True, False]])
    A = fixed_graph(pos, present, 10.0, max_hop=2)[0]
    assert A[0].diagonal()[:4].gt(0).all() and A[:, 4, :4].abs().sum() == 0 and A[:, :4, 4].abs().sum() == 0
    assert A[0, 4, 4] == 1 and A[1:, 4, 4].abs().sum() == 0  # the empty slot: only its own self-loop (GRIP++)
    assert A[1, 0, 1] > 0 and A[1, 0, 2] == 0 and A[2, 0, 2] > 0 and A[:, 0, 3].sum() == 0
    # column j: 1/deg(j); agent 1 reaches 0, 1, 2, 3 within 2 hops
    np.testing.assert_allclose(A[:, :, 1].sum(0)[:4].numpy(), [0.25] * 4, atol=1e-7)


def test_graph_from_built_windows_equals_brute_force_on_world_positions(tmp_path):
    from satp.contracts.window_store import WindowStore
    from satp.data.windows import build_windows
    from tests.windows_helpers import random_record, write_record

    write_record(tmp_path, random_record(np.random.default_rng(2), 20, 16, scale=25.0))
    build_windows(tmp_path, max_agents=24, require_splits=())
    st = WindowStore(tmp_path / "windows")
    r, hop = st.meta["neighbor_radius"], st.meta["max_hop"]
    hist, present = np.array(st.array("hist_xy")), np.array(st.array("present"))
    world = hist[:, :, -1].transpose(0, 2, 1) + st.array("origin")[:, None, :]  # (S, V, 2) world metres
    got = fixed_graph(torch.from_numpy(hist[:, :, -1]).transpose(1, 2), torch.from_numpy(present), r, hop).numpy()
    for s in range(len(st)):
        np.testing.assert_allclose(got[s], brute_graph(world[s], present[s], r, hop), atol=1e-6)

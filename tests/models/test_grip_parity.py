"""The predictor's graph equals GRIP++'s official construction (xincoder/GRIP), empty slots included.

``official_adjacency`` transcribes the two steps of the official code: the
neighbour matrix of ``data_process.py`` (agents observed at the last history
frame, pairwise distance below the radius, self included, zero rows and
columns for the other slots) and ``layers/graph.py``'s ``Graph`` (hop
distances from ``matrix_power(A, d)`` for d = 0..max_hop, adjacency of every
pair within max_hop, column normalisation ``A @ diag(1/colsum)``, split by
hop). ``matrix_power(A, 0)`` is the identity, so every slot, empty ones
included, has a hop-0 self-loop.
"""

from __future__ import annotations

import numpy as np
import torch

from satp.contracts.graph import fixed_graph
from satp.models.base import GripAdapter, last_observed
from satp.models.grip import GripConfig, GripPredictor
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows


def official_adjacency(xy: np.ndarray, present: np.ndarray, radius: float, max_hop: int) -> np.ndarray:
    """(max_hop + 1, V, V) for one sample: xy (V, 2) at t0, present (V,)."""
    V = len(xy)
    idx = np.flatnonzero(present)  # data_process.py puts the visible objects first; the order is immaterial
    neighbor = np.zeros((V, V))
    d = np.linalg.norm(xy[idx][:, None] - xy[idx][None], axis=-1)
    neighbor[np.ix_(idx, idx)] = (d < radius).astype(int)
    hop_dis = np.zeros((V, V)) + np.inf
    transfer = [np.linalg.matrix_power(neighbor, k) for k in range(max_hop + 1)]
    arrive = np.stack(transfer) > 0
    for k in range(max_hop, -1, -1):
        hop_dis[arrive[k]] = k
    A = np.zeros((V, V))
    for k in range(max_hop + 1):
        A[hop_dis == k] = 1
    dl = A.sum(0)
    dn = np.zeros((V, V))
    for i in range(V):
        if dl[i] > 0:
            dn[i, i] = dl[i] ** -1
    ad = A @ dn
    out = np.zeros((max_hop + 1, V, V))
    for k in range(max_hop + 1):
        out[k][hop_dis == k] = ad[hop_dis == k]
    return out


def test_fixed_graph_equals_the_official_construction(tmp_path):
    store = WindowStore(make_windows(tmp_path / "w", n_samples=6, V=10, seed=2, radius=12.0))
    r, hop = float(store.meta["neighbor_radius"]), int(store.meta["max_hop"])
    batch = {k: torch.from_numpy(np.array(store.array(k)[:6])) for k in ("hist_xy", "present", "features")}
    pos = last_observed(batch).transpose(1, 2)
    present = batch["present"].bool()
    assert (~present).any() and present.any()  # the fixture has empty slots
    got = fixed_graph(pos, present, r, hop).numpy()
    for s in range(6):
        want = official_adjacency(pos[s].numpy().astype(np.float64), present[s].numpy(), r, hop)
        np.testing.assert_allclose(got[s], want, atol=1e-6)


def test_predictor_output_with_the_official_adjacency_matches_to_1e_5(tmp_path):
    torch.manual_seed(0)
    store = WindowStore(make_windows(tmp_path / "w", n_samples=4, V=10, seed=4, radius=12.0))
    r, hop = float(store.meta["neighbor_radius"]), int(store.meta["max_hop"])
    cfg = GripConfig(num_node=10, max_hop=hop, future=int(store.meta["future"]))
    adapter = GripAdapter(GripPredictor(cfg).eval(), r, hop)
    with torch.no_grad():  # a non-trivial edge importance, so empty slots' self-loops matter
        for p in adapter.model.edge_importance:
            p.add_(torch.rand_like(p))
    batch = {k: torch.from_numpy(np.array(store.array(k)[:4])) for k in
             ("features", "hist_xy", "fut_xy", "fut_mask", "present", "target", "origin", "group")}
    x, A, present = adapter.inputs(batch)
    pos = last_observed(batch).transpose(1, 2)
    A_off = torch.from_numpy(np.stack([official_adjacency(pos[s].numpy().astype(np.float64),
                                                          present[s].numpy(), r, hop) for s in range(4)])).float()
    with torch.no_grad():
        ours = adapter.model(x, A, present)
        theirs = adapter.model(x, A_off, present)
        no_loop = adapter.model(x, fixed_graph(pos, present, r, hop, empty_self_loops=False), present)
    np.testing.assert_allclose(ours[0].numpy(), theirs[0].numpy(), atol=1e-5)
    assert (ours[0] - no_loop[0]).abs().max() > 1e-5  # the option really changes the function

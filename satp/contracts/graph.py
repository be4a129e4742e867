"""The fixed interaction graph of GRIP++ (Sec. III-A, Fig. 2), batched in torch.

Agents within ``radius`` metres of each other at the current frame t0 are
neighbours (self-loops included for present agents). Hop distances up to
``max_hop`` are computed from powers of that matrix; the adjacency of all
reachable pairs is column-normalised (A D^-1, GRIP++'s ``normalize_adjacency``)
and split by hop distance into ``max_hop + 1`` matrices.

Empty slots. GRIP++'s ``layers/graph.py`` computes hop distances from
``matrix_power(A, d)`` for d = 0 .. max_hop, and ``matrix_power(A, 0)`` is
the identity: every slot, empty ones included, has hop distance 0 to itself,
so an empty slot carries a self-loop of weight 1 in the hop-0 matrix. That
self-loop reaches present agents through the learned edge importance (which
is added to every hop matrix), so it changes the predictor's function.
``empty_self_loops=True`` (default) reproduces GRIP++ exactly
(``tests/models/test_grip_parity.py``); ``False`` gives empty slots no edge at all.
"""

from __future__ import annotations

import torch


def fixed_graph(pos: torch.Tensor, present: torch.Tensor, radius: float, max_hop: int = 2,
                empty_self_loops: bool = True) -> torch.Tensor:
    """Hop-split, normalised adjacency.

    Args:
        pos: (B, V, 2) positions at t0, metres (any common frame).
        present: (B, V) bool, agent observed at t0.
        radius: neighbour radius, metres.
        max_hop: number of hops kept.
        empty_self_loops: give empty slots their hop-0 self-loop, as GRIP++ does.

    Returns:
        (B, max_hop + 1, V, V) float32: entry [b, k, i, j] = 1 / deg(j) when the
        hop distance between i and j is k (deg = number of agents within
        ``max_hop`` hops of j, itself included), else 0.
    """
    pos = pos.float()
    pres = present.bool()
    dist = torch.cdist(pos, pos)
    pair = pres[:, :, None] & pres[:, None, :]
    a1 = ((dist < radius) & pair).float()  # self-loops: dist 0 < radius
    B, V, _ = a1.shape
    hop = torch.full((B, V, V), max_hop + 1, dtype=torch.long, device=pos.device)
    eye = torch.eye(V, dtype=torch.bool, device=pos.device).expand(B, V, V)
    hop[eye if empty_self_loops else eye & pair] = 0
    reach = a1 > 0
    power = a1
    for d in range(1, max_hop + 1):
        hop[(reach) & (hop > d)] = d
        if d < max_hop:
            power = torch.bmm(power, a1).clamp_(max=1.0)
            reach = power > 0
    within = hop <= max_hop
    deg = within.float().sum(dim=1)  # column sums (B, V)
    inv = torch.where(deg > 0, 1.0 / deg.clamp(min=1.0), torch.zeros_like(deg))
    ad = within.float() * inv[:, None, :]
    return torch.stack([ad * (hop == k) for k in range(max_hop + 1)], dim=1)

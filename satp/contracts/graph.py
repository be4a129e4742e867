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
    dist = torch.cdist(pos, pos, compute_mode=_cdist_mode(pos.shape[1]))
    pair = pres[:, :, None] & pres[:, None, :]
    a1 = ((dist < radius) & pair).float()  # self-loops: dist 0 < radius
    B, V, _ = a1.shape
    eye = torch.eye(V, dtype=torch.bool, device=pos.device).expand(B, V, V)
    return _split_by_hop(a1, eye if empty_self_loops else eye & pair, max_hop)


def _split_by_hop(a1: torch.Tensor, hop0: torch.Tensor, max_hop: int) -> torch.Tensor:
    """(B, n, n) 0/1 neighbour matrix and (B, n, n) bool hop-0 entries -> (B, max_hop + 1, n, n) normalised
    hop matrices (hop distances from powers of ``a1``; columns divided by the agents within ``max_hop``)."""
    B, n, _ = a1.shape
    hop = torch.full((B, n, n), max_hop + 1, dtype=torch.long, device=a1.device)
    hop[hop0] = 0
    reach = a1 > 0
    power = a1
    for d in range(1, max_hop + 1):
        hop[(reach) & (hop > d)] = d
        if d < max_hop:
            power = torch.bmm(power, a1).clamp_(max=1.0)
            reach = power > 0
    within = hop <= max_hop
    deg = within.float().sum(dim=1)  # column sums (B, n)
    inv = torch.where(deg > 0, 1.0 / deg.clamp(min=1.0), torch.zeros_like(deg))
    ad = within.float() * inv[:, None, :]
    return torch.stack([ad * (hop == k) for k in range(max_hop + 1)], dim=1)


def _cdist_mode(n: int) -> str:
    """torch.cdist's own default choice for n x n points, spelt out (the matmul form above 25 points)."""
    return "use_mm_for_euclid_dist" if n > 25 else "donot_use_mm_for_euclid_dist"


def fixed_graph_one(pos: torch.Tensor, present: torch.Tensor, radius: float, max_hop: int = 2,
                    empty_self_loops: bool = True) -> torch.Tensor:
    """:func:`fixed_graph` of one sample (B = 1) from its present agents only: the same (1, K, V, V) matrix.

    Present agents connect only to each other and an empty slot only to itself
    (hop 0, degree 1), so the graph is the present block's graph, scattered into
    V x V, plus the empty slots' self-loops. The block's distances are computed
    in the V-point form (``compute_mode``), so that no pair at the radius falls
    the other side of it (tested equal to :func:`fixed_graph` on random frames).
    Used per frame online, where ~20 of 120 slots are occupied.
    """
    V = pos.shape[1]
    P = present[0].bool().nonzero(as_tuple=False).squeeze(1)
    n = len(P)
    p = pos[:, P].float()
    dist = torch.cdist(p, p, compute_mode=_cdist_mode(V))
    a1 = (dist < radius).float()
    sub = _split_by_hop(a1, torch.eye(n, dtype=torch.bool, device=pos.device)[None], max_hop)
    out = torch.zeros(1, max_hop + 1, V, V, device=pos.device)
    out[0][:, P[:, None], P[None, :]] = sub[0]
    if empty_self_loops:
        e = (~present[0].bool()).nonzero(as_tuple=False).squeeze(1)
        out[0, 0, e, e] = 1.0
    return out

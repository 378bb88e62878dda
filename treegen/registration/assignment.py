"""Many small linear assignment problems at once.

Problems up to ``BRUTE_FORCE_MAX`` rows are solved exactly in one batched
tensor operation over all permutations; larger ones (rare in trees: a node
with more than six children) go to ``scipy.optimize.linear_sum_assignment``.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

from ..geometry._cache import tensor_cache

__all__ = ["solve_assignments"]

BRUTE_FORCE_MAX = 6
_MAX_ELEMENTS = 1 << 24


@tensor_cache(None)
def _permutations(k: int) -> torch.Tensor:
    return torch.tensor(list(itertools.permutations(range(k))), dtype=torch.int64)


def solve_assignments(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost perfect matchings of ``G`` square problems.

    Args:
        cost: ``(G, K, K)`` costs (rows and columns padded with dummies by the caller).

    Returns:
        ``col (G, K) int64`` (row ``i`` takes column ``col[g, i]``) and ``total (G,)``.
    """
    G, K, _ = cost.shape
    if G == 0 or K == 0:
        return torch.zeros(G, K, dtype=torch.int64), cost.new_zeros(G)
    if K <= BRUTE_FORCE_MAX:
        perms = _permutations(K).to(cost.device)  # (K!, K)
        rows = torch.arange(K, device=cost.device)
        cols = torch.empty(G, K, dtype=torch.int64, device=cost.device)
        total = cost.new_empty(G)
        step = max(1, _MAX_ELEMENTS // (perms.numel()))
        for start in range(0, G, step):  # memory bound, not a loop over problems
            c = cost[start : start + step]
            sums = c[:, rows[None, :], perms].sum(-1)  # (g, K!)
            best, arg = sums.min(1)
            cols[start : start + step] = perms[arg]
            total[start : start + step] = best
        return cols, total
    from scipy.optimize import linear_sum_assignment

    c_np = cost.detach().cpu().numpy()
    cols = np.empty((G, K), dtype=np.int64)
    for g in range(G):  # only nodes with more than BRUTE_FORCE_MAX children get here
        r, c = linear_sum_assignment(c_np[g])
        cols[g, r] = c
    cols_t = torch.from_numpy(cols).to(cost.device)
    total = cost.gather(2, cols_t[..., None]).squeeze(-1).sum(1)
    return cols_t, total

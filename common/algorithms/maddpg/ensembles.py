"""Policy ensembles' bookkeeping (algo.ensemble = K): which rows of a joint batch each
sub-policy acted in, and each row's tensors from the sub-policy that acted in it.

A transition carries, per agent, the index of the sub-policy that acted (replay's
policy_index); a sub-policy's actor loss is taken over its rows only, and every target a' is
the acting sub-policy's.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from marl_zenoh.algorithms.base import Batch, select_rows


def pick_rows(per_k: Sequence[torch.Tensor], index: torch.Tensor) -> torch.Tensor:
    """Row r from per_k[index[r]] (per_k[k]: sub-policy k's rows). An index beyond K, which
    only a forged message can send, reads sub-policy 0."""
    out = per_k[0]
    for k in range(1, len(per_k)):
        out = torch.where((index == k).unsqueeze(-1), per_k[k], out)
    return out


def by_sub_policy(
    per_k: Sequence[Sequence[torch.Tensor]], index: tuple[torch.Tensor, ...], agents: Sequence[int]
) -> list[torch.Tensor]:
    """Every agent's tensors (per_k[k]: each agent's from sub-policy k), those of `agents` row
    by row from the sub-policy that acted in the row (pick_rows)."""
    out = list(per_k[0])
    for i in agents:
        out[i] = pick_rows([actions[i] for actions in per_k], index[i])
    return out


def rows_of(
    k: int, members: Sequence[int], batch: Batch, acts: Sequence[torch.Tensor]
) -> tuple[Batch, list[torch.Tensor], torch.Tensor | None] | None:
    """Sub-policy k's share of the batch for a group: the rows where a member acted with k,
    the others' actions there, and (shared groups) which stacked rows are k's; None: no
    row."""
    hit = [batch.policy_index[i] == k for i in members]
    rows = torch.stack(hit).any(dim=0).nonzero().squeeze(-1)
    if rows.numel() == 0:
        return None
    weights = None
    if len(members) > 1:
        weights = torch.cat([h[rows] for h in hit]).to(batch.rew[0].dtype)
    return select_rows(batch, rows), [a[rows] for a in acts], weights

"""The learner's side of the kinds that never train (random, scripted, frozen, human; each
kind's policy lives in its own module). They act on workers and send their transitions like
any agent; in the learner they only answer for their next actions a', which the centralised
critics of the trainable teams need."""

from __future__ import annotations

from collections.abc import Callable

import torch

from marl_zenoh.algorithms import registry
from marl_zenoh.algorithms.base import Batch, SubPolicies, TeamLearner, TeamPolicy
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


class FixedPolicy(TeamPolicy):
    """A policy of a kind that never trains."""

    trainable = False

    def known(self, member: int, action: torch.Tensor) -> Callable[[], torch.Tensor] | None:
        """What is known of member's policy where it chose `action` (a tensor of rows), for
        the metrics of the others' inferred policies: its probabilities for a categorical
        policy, the action of a deterministic one; None where nothing is."""
        return None


class FixedLearner(TeamLearner):
    """A team that never trains, in the learner: a' from its own policy (a uniform sample for
    random, the function for scripted, the checkpoint's actor for frozen: with an ensemble the
    sub-policy that acted in the row). A person cannot be asked what they would have done: a
    human's a' is the action they took in the sampled transition, since a held key usually
    stays held for the next step; a team inferring the others' policies (algo.infer_policies)
    takes its own approximation instead.

    For those inferred policies' metrics, Batch.next_policy gets what the policy says is known
    of it at o' (FixedPolicy.known)."""

    trainable = False

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        self.policy: FixedPolicy | None = None
        kind = registry.get(team.kind)
        if not kind.interactive:
            self.policy = kind.classes()[0](spec, team, seed)

    def _ask(self, batch: Batch, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        if self.policy is None:
            return [batch.act[i] for i in self.members]
        if isinstance(self.policy, SubPolicies):  # the a' of the sub-policy that acted
            self.policy.choose([batch.policy_index[i].cpu().numpy() for i in self.members])
        actions = self.policy.act([obs[i].cpu().numpy() for i in self.members], explore=False)
        return [torch.as_tensor(a, device=self.device) for a in actions]

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        out = self._ask(batch, batch.next_obs)
        if self.policy is not None:
            for m, (i, a) in enumerate(zip(self.members, out, strict=True)):
                known = self.policy.known(m, a)
                if known is not None:
                    batch.next_policy[i] = known
        return out

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._ask(batch, batch.obs)

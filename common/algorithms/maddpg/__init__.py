"""MADDPG (Lowe et al., 2017, Algorithm 1), with independent DDPG as its local-critic variant
and MATD3 as its twin-critic one: the kinds maddpg, ddpg and matd3 of a roster team.

Decentralised actors mu_i(o_i); one critic per agent, Q_i(x, a_1..a_N) seeing every agent's
observation and action (maddpg) or only its own (ddpg). Actions are soft, reparameterised
samples over the actor's logits (Gumbel-softmax, or relaxed Bernoulli for the sigmoid head),
which MPE accepts as action vectors. Options beyond the paper, each off by default: a team
sharing one actor and one critic (each network runs once on the members' stacked batch), the
others' current or joint actions in the actor loss, and n-step targets.

A centralised critic sees every agent of the env, its own team's and the others'; the others'
a' in its target come from their own teams' policies (TeamLearner.next_actions), and their
actions in the actor loss from the batch, or with "current"/"joint" from their policies now
(the joint gradient flows only into this team's actors: another team's critic does not train
them).

The paper's two extensions (section 4), each off by default. Inferred policies
(algo.infer_policies): each agent i learns mu_hat_ij of every other agent j its critic sees,
from o_j and the actions a_j replay holds, by maximum likelihood with an entropy bonus, and its
critic target takes a'_j = mu_hat'_ij(o'_j) (a target copy) instead of j's own policy. Policy
ensembles (algo.ensemble = K): K actors (and target actors) per agent; the worker draws one per
agent per episode and the index travels with the transitions (replay's policy_index).

Modules: losses (the equations), critics and actor_updates (an update's critic and actor
steps), ensembles (sub-policies' rows), inference (inferred policies), learner (MADDPG, the
learning half) and acting (DeterministicActors, what a worker acts with); the helpers every
kind shares are marl_zenoh.algorithms.training's.
"""

from marl_zenoh.algorithms.maddpg.acting import DeterministicActors
from marl_zenoh.algorithms.maddpg.inference import InferredPolicy
from marl_zenoh.algorithms.maddpg.learner import MADDPG
from marl_zenoh.algorithms.maddpg.losses import actor_loss, critic_target, group_actions
from marl_zenoh.algorithms.training import (
    critic_groups,
    critic_loss,
    critic_view,
    lr_scale,
    optimizer_step,
    soft_update,
    stacked,
)

__all__ = [
    "MADDPG",
    "DeterministicActors",
    "InferredPolicy",
    "actor_loss",
    "critic_groups",
    "critic_loss",
    "critic_target",
    "critic_view",
    "group_actions",
    "lr_scale",
    "optimizer_step",
    "soft_update",
    "stacked",
]

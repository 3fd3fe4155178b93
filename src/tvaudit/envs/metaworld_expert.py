"""Meta-World's scripted experts: the demonstrators of the bank's training data and DAgger's labellers."""

from __future__ import annotations

import numpy as np

# Meta-World's reach experts steer the hand body to the goal, but the env measures success at the TCP
# (the fingers' midpoint), TCP_BELOW_HAND lower: the stock expert ends 4.5 cm off a 5 cm success ball,
# and policies cloned from it hover just outside. These skills' experts aim the TCP at the goal instead.
TCP_BELOW_HAND = 0.045  # m, measured in every reach env (tested)
TCP_AIMED = ("reach", "reach-wall")


class _TcpAimedExpert:
    def __init__(self, stock):
        self.stock = stock

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.array(obs, dtype=np.float64)
        obs[-3:] += (0.0, 0.0, TCP_BELOW_HAND)  # the goal slot: the hand's target is above the goal
        return self.stock.get_action(obs)


def scripted_expert(skill: str):
    """Meta-World's scripted policy for `skill` (get_action(obs) -> 4-d action); reach skills aim the TCP."""
    from metaworld.policies import ENV_POLICY_MAP

    stock = ENV_POLICY_MAP[f"{skill}-v3"]()
    return _TcpAimedExpert(stock) if skill in TCP_AIMED else stock

"""Driving agents by CLI name. Privileged drivers see the world state; learned policies
(later issues) see observations."""

from __future__ import annotations

from mpa.agents.route_follower import RouteFollower

AGENTS = {"route-follower": RouteFollower}


LEARNED = ("ltf", "vad", "ad-mlp")


def make_agent(name: str, **kwargs):
    """A driver by CLI name: privileged ones, or a trained base policy from assets/policies."""
    if name in AGENTS:
        return AGENTS[name](**kwargs)
    if name in LEARNED:
        from mpa.policies.agent import PolicyAgent

        return PolicyAgent.from_name(name)
    raise KeyError(f"unknown agent {name!r}; known: {', '.join(sorted(AGENTS) + list(LEARNED))}")

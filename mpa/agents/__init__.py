"""Driving agents by CLI name. Privileged drivers see the world state; learned policies
(later issues) see observations."""

from __future__ import annotations

from mpa.agents.route_follower import RouteFollower

AGENTS = {"route-follower": RouteFollower}


def make_agent(name: str, **kwargs):
    if name not in AGENTS:
        raise KeyError(f"unknown agent {name!r}; known: {', '.join(sorted(AGENTS))}")
    return AGENTS[name](**kwargs)

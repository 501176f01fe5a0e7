"""Driving agents by CLI name. Privileged drivers see the world state; learned policies see
observations (cameras, ego history)."""

from __future__ import annotations

from mpa.agents.route_follower import RouteFollower

AGENTS = {"route-follower": RouteFollower}


LEARNED = ("ltf", "vad", "ad-mlp")
BASELINES = ("ad-mlp-cf", "bc-safe", "diffusion")


def known_agents() -> list[str]:
    return sorted(AGENTS) + list(LEARNED) + list(BASELINES) + ["mpa:BASE[+OPTION...]", "oracle:BASE"]


def make_agent(name: str, seed: int = 0, models: tuple = (), **kwargs):
    """A driver by CLI name: privileged ones, a trained base policy or baseline from
    assets/policies, the MPA agent ``mpa:BASE[+OPTION...]`` (checkpoints from the ``models``
    folders, then assets/mpa), or the privileged reference ``oracle:BASE``."""
    if name in AGENTS:
        return AGENTS[name](**kwargs)
    if name in LEARNED or name in ("ad-mlp-cf", "bc-safe"):
        from mpa.policies.agent import PolicyAgent

        return PolicyAgent.from_name(name)
    if name == "diffusion":
        import dataclasses

        from mpa.errors import InputError
        from mpa.method.checkpoint import load_model
        from mpa.policies.agent import ASSETS, PolicyAgent

        folder = ASSETS / name
        if not (folder / "config.json").is_file():
            raise InputError(f"no checkpoint for {name!r} in {folder}; train it with `mpa train baseline {name}`")
        model = load_model(folder, "diffusion-planner", device="cpu")
        model.cfg = dataclasses.replace(model.cfg, seed=seed)
        return PolicyAgent(model)
    if name.startswith("mpa:"):
        from mpa.method.agent import MPAAgent

        return MPAAgent.from_name(name, seed=seed, models=tuple(models))
    if name.startswith("oracle:"):  # privileged reference: candidates scored by the simulator
        from mpa.agents.oracle import OracleSelector

        return OracleSelector(make_agent(name[len("oracle:") :], seed=seed, models=models), seed=seed)
    from mpa.errors import UnknownName

    raise UnknownName(f"unknown agent {name!r}; known: {', '.join(known_agents())}")

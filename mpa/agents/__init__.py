"""Drivers of the engine's worlds: the agent protocol (``base``), the privileged route follower
and the oracle. Agents are built by name through ``mpa.registry``."""

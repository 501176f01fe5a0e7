"""Scenes: map, route, expert log, agent scenario and static points, on disk as a folder."""

from mpa.scene.io import load_scene, save_scene
from mpa.scene.model import AgentSpec, Lane, Scene

__all__ = ["AgentSpec", "Lane", "Scene", "load_scene", "save_scene"]

"""Camera observer: the six rig cameras rendered from the scene's splats plus the posed agent
splats, as HUGSIM's observation {'rgb', 'semantic', 'depth'} per camera."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from mpa.errors import InputError
from mpa.render.assets import asset_splats
from mpa.render.cameras import NUSCENES_RIG
from mpa.render.rasterizer import SplatRenderer
from mpa.render.splats import GaussianCloud


class SceneRenderer:
    """Static splats of a scene + one splat asset per moving agent, posed per frame."""

    def __init__(self, scene):
        if scene.splats is None:
            raise InputError(f"scene {scene.id!r} has no splats.ply; cameras need a splat scene")
        self.scene = scene
        self.renderer = SplatRenderer(scene.splats)
        self.assets = [
            None if a.params.get("parked") else asset_splats(a.kind, a.length, a.width, a.height, seed=i)
            for i, a in enumerate(scene.agents)
        ]

    def dynamic(self, agents: np.ndarray, valid: np.ndarray) -> GaussianCloud:
        parts = [
            asset.transformed(agents[i, :3]) for i, asset in enumerate(self.assets) if asset is not None and valid[i]
        ]
        return GaussianCloud.concat(parts)

    def render_worlds(self, state, height: int, width: int, rig=NUSCENES_RIG) -> np.ndarray:
        """(B, cameras, H, W, 3) uint8 RGB of every world of an engine state, cameras in rig
        order; all worlds' cameras are rendered by one call of the compiled kernels."""
        frames = [
            (state.ego[b, :3], self.dynamic(state.agents[b], state.agent_valid[b])) for b in range(state.batch_size)
        ]
        views = self.renderer.render_rigs(frames, height, width, rig)
        return np.stack([np.stack([v[c.name].rgb for c in rig]) for v in views])

    def render(self, ego_pose, agents, valid, height: int, width: int, rig=NUSCENES_RIG):
        return self.renderer.render_rig(
            np.asarray(ego_pose[:3], float), self.dynamic(agents, valid), height, width, rig
        )


class CameraObserver:
    """Observation {'rgb': {cam: (H, W, 3) uint8}, 'semantic': {cam: (H, W) uint8},
    'depth': {cam: (H, W) float32}} at a configurable resolution."""

    def __init__(self, height: int = 112, width: int = 200, rig=NUSCENES_RIG):
        self.height, self.width, self.rig = height, width, rig
        self._cache: dict[int, SceneRenderer] = {}

    def space(self, engine) -> spaces.Space:
        h, w = self.height, self.width
        names = [c.name for c in self.rig]
        return spaces.Dict(
            {
                "rgb": spaces.Dict({n: spaces.Box(0, 255, (h, w, 3), np.uint8) for n in names}),
                "semantic": spaces.Dict({n: spaces.Box(0, 255, (h, w), np.uint8) for n in names}),
                "depth": spaces.Dict({n: spaces.Box(0.0, np.inf, (h, w), np.float32) for n in names}),
            }
        )

    def observe(self, engine, state, world: int = 0) -> dict:
        key = id(engine)
        if key not in self._cache:
            self._cache = {key: SceneRenderer(engine.scene)}
        outs = self._cache[key].render(
            state.ego[world], state.agents[world], state.agent_valid[world], self.height, self.width, self.rig
        )
        return {
            "rgb": {n: o.rgb for n, o in outs.items()},
            "semantic": {n: o.semantic for n, o in outs.items()},
            "depth": {n: o.depth for n, o in outs.items()},
        }

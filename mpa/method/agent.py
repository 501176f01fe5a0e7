"""The MPA agent: base plan -> K adapter samples -> per-principle Q -> argmax of the weighted Q.

What an agent name such as ``mpa:ltf+paper+k=10`` asks of it (the options, their checks and
the default selection) is ``mpa.method.options``; this module loads the checkpoints a
configuration names and acts on it, every world of a batch at once.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch

from mpa.agents.base import Agent, Decision, episode_seeds
from mpa.counterfactual.augment import AugmentConfig, augment
from mpa.counterfactual.returns import braking_plans
from mpa.errors import InputError
from mpa.method.options import UNSAFE_COLLISION_Q, MPAConfig
from mpa.metrics.hugsim import plan_comfort
from mpa.policies.agent import PolicyAgent
from mpa.sim.rewards import Principle


def method_assets() -> Path:
    """The shipped adapter and Q-model checkpoints (``assets/mpa``)."""
    from mpa.resources import assets_dir

    return assets_dir("mpa")


def find_model(name: str, search: tuple[Path, ...]) -> Path | None:
    """The first ``FOLDER/name`` holding a checkpoint, over the search folders in order."""
    for root in search:
        if (Path(root) / name / "config.json").is_file():
            return Path(root) / name
    return None


class MPAAgent(Agent):
    """``mpa:BASE[+OPTION...]``: the base policy's plan, K adapter samples, their learned
    per-principle Q and the selection rule of ``cfg``. Its collaborators are used as given:
    sampling settings (``steps=``, ``ddpm``) are passed to each sampling call, and the cameras
    the Q model needs are asked of the base agent per call."""

    selects = True

    def __init__(self, base_agent: PolicyAgent, adapter, value, cfg: MPAConfig, ensemble=()):
        """``value``: the Q model (an ensemble's first member); ``ensemble``: its other members."""
        self.base, self.adapter, self.value, self.cfg = base_agent, adapter, value, cfg
        self.others = list(ensemble)
        if value is not None and len(self.others) + 1 != cfg.members:
            raise InputError(f"MPA needs {cfg.members} Q models (ensemble=N, value2=NAME), got {len(self.others) + 1}")
        # a member whose frozen encoder is an earlier member's (the same LTF or perception weights:
        # every member of a family) reuses that one's scene encoding, the same numbers without the
        # work: _scene_source[i] is the index (0: the first member, j: others[j - 1]) or None
        models = [value, *self.others]
        self._scene_source = [
            next((j for j in range(i + 1) if _same_encoder(models[j], m)), None) for i, m in enumerate(self.others)
        ]
        self._seeds = np.zeros(0, np.int64)  # the worlds' episode seeds, set by reset
        if adapter is not None and cfg.inference_steps and cfg.inference_steps > adapter.cfg.diffusion.train_steps:
            raise InputError(
                f"MPA denoising steps {cfg.inference_steps} exceed the adapter's {adapter.cfg.diffusion.train_steps}"
                " training steps"
            )

    def reset(self, engine, state, history=None, seeds=None) -> None:
        self.base.reset(engine, state, history, seeds)
        self._seeds = episode_seeds(seeds, self.cfg.seed, state.batch_size)

    def keep_worlds(self, index: np.ndarray) -> None:
        self.base.keep_worlds(index)
        self._seeds = self._seeds[np.asarray(index)]

    @property
    def enabled(self) -> np.ndarray:
        return np.asarray(self.cfg.enabled, bool)

    @property
    def weight_scale(self) -> np.ndarray:
        """(4,) the agent's own multipliers of the caller's principle weights."""
        return np.asarray(self.cfg.weights, float)

    @staticmethod
    def from_name(name: str, seed: int = 0, assets: Path | None = None, models: tuple[Path, ...] = ()) -> MPAAgent:
        """``models``: folders searched for checkpoints before ``assets`` (default: assets/mpa)."""
        from mpa.method.checkpoint import load_model

        cfg = MPAConfig.parse(name, seed)
        search = (*map(Path, models), Path(assets) if assets is not None else method_assets())
        where = " or ".join(str(p) for p in search)
        base = PolicyAgent.from_name(cfg.base)
        adapter = value = None
        if cfg.adapter:
            wanted = cfg.adapter_folder
            folder = find_model(wanted, search)
            if folder is None:
                raise InputError(
                    f"no adapter checkpoint {wanted!r} for {name!r} in {where}; train it with `mpa train adapter`"
                )
            adapter = load_model(folder, "adapter", device="cpu")
            if adapter.cfg.base != cfg.base:
                raise InputError(f"{folder}: an adapter of {adapter.cfg.base!r}, {name!r} needs one of {cfg.base!r}")
        members = []
        for wanted in cfg.value_folders if cfg.value else ():
            folder = find_model(wanted, search)
            if folder is None:
                raise InputError(
                    f"no Q-model checkpoint {wanted!r} for {name!r} in {where}; train it with `mpa train value`"
                )
            members.append(load_model(folder, "value", device="cpu"))
        if cfg.value:
            value = members[0]
        return MPAAgent(base, adapter, value, cfg, ensemble=members[1:])

    @torch.no_grad()
    def act(self, engine, state, weights=None, enabled=None) -> Decision:
        """weights / enabled (4,) from the caller multiply / restrict the agent's own. The B worlds'
        candidates are sampled and scored as one batch; what is per world (the base policy, the
        Q model's scene encoding, each world's random stream) runs per world."""
        from mpa.counterfactual.oracle import rank

        b = state.batch_size
        if len(self._seeds) != b:
            raise InputError(
                f"MPAAgent: reset with {len(self._seeds)} worlds, asked to act in {b}"
                " (reset(engine, state) before act())"
            )
        # the Q model sees the cameras even for an ego-only base
        images, feats = self.base.observe(engine, state, images=self.value is not None)
        step, crc = int(state.step[0]), zlib.crc32(engine.scene.id.encode())
        streams = [[int(s), step, crc] for s in self._seeds]  # each world's random stream this step
        pol = self.base.policy
        out = pol.forward_worlds(torch.as_tensor(images), torch.as_tensor(feats))
        waypoints, latent = out["waypoints"], out["latent"]
        base_plan = waypoints.double().numpy()  # (B, H, 2)
        w = self.weight_scale * (1.0 if weights is None else np.asarray(weights, float))
        on = self.enabled & (True if enabled is None else np.asarray(enabled, bool))
        scene = self.value.scene(torch.as_tensor(images)) if self.value is not None else None
        ego = torch.as_tensor(feats)
        if self.adapter is not None:
            gens = [torch.Generator().manual_seed(int(np.random.SeedSequence(s).generate_state(1)[0])) for s in streams]
            sample = dict(scheduler=self.cfg.scheduler, inference_steps=self.cfg.inference_steps)
            if self.cfg.guidance and self.value is not None:  # guided sampling: one world at a time
                wt = torch.as_tensor(w * on, dtype=torch.float32)
                cands = np.concatenate(
                    [self._guided(i, scene, ego, latent, waypoints, gens[i], wt, sample) for i in range(b)]
                )
            else:
                cands = self.adapter.sample(latent, ego, waypoints, self.cfg.samples, gens, **sample).double().numpy()
        else:
            cands = self._augmentations(base_plan, streams)
        if self.cfg.fallback:  # after the own candidates: a stop on the route (the ego's speed and route only)
            cands = np.concatenate([cands, braking_plans(engine, state)[:, None]], 1)
        if self.cfg.augment:  # then the base plan's 21 behaviours, last (augment=unsafe counts them from the end)
            cands = np.concatenate([cands, self._augmentations(base_plan, streams)], 1)
        keep_base = self.value is not None and self.cfg.margin is not None
        if keep_base:
            cands = np.concatenate([base_plan[:, None], cands], 1)
        rows = np.arange(b)
        if self.value is not None:
            q = self.value(*scene, ego, torch.as_tensor(cands)).double().numpy()  # (B, K, 4)
            totals = np.stack([rank(q[i], w, on) for i in rows])
            if self.others:  # an ensemble: mean Q; totals mean - pessimism * std over the members
                q, totals = self._ensemble(q, totals, scene, torch.as_tensor(images), ego, cands, w, on)
            ranked = self._comfortable_only(totals, cands, engine.config.plan_dt)
            if self.cfg.augment == "unsafe":  # the augmentations (the last 21) only where no own candidate is safe
                own = cands.shape[1] - AugmentConfig().count
                safe = q[:, :own, Principle.COLLISION].max(1) >= UNSAFE_COLLISION_Q
                ranked = np.where(safe[:, None] & (np.arange(cands.shape[1]) >= own), -np.inf, ranked)
            if keep_base:  # candidate 0 is the base plan: a sample must beat it by the margin
                best = 1 + np.argmax(ranked[:, 1:], 1)
                chosen = np.where(ranked[rows, best] > ranked[:, 0] + self.cfg.margin, best, 0)
            else:
                chosen = np.argmax(ranked, 1)
        else:  # no value model: the sample nearest the mean of the samples
            q = np.zeros((*cands.shape[:2], 4))
            totals = np.stack([-np.abs(cands[i] - cands[i].mean(0)).sum((1, 2)) for i in rows])
            chosen = np.argmax(self._comfortable_only(totals, cands, engine.config.plan_dt), 1)
        chosen = chosen.astype(np.int64)
        return Decision(cands[rows, chosen], base_plan, cands, q, totals, chosen)

    @staticmethod
    def _augmentations(base_plan: np.ndarray, streams) -> np.ndarray:
        """(B, 21, H, 2) the augmentations of each world's base plan, noise from its stream."""
        return np.stack([augment(base_plan[i], rng=np.random.default_rng(s)).plans for i, s in enumerate(streams)])

    def _comfortable_only(self, totals: np.ndarray, cands: np.ndarray, plan_dt: float) -> np.ndarray:
        """(B, K) the totals selection ranks: with ``comfort``, -inf for each candidate that fails
        HUGSIM's comfort checks in a world where some candidate passes them (a world with no
        comfortable candidate ranks them all). Without it, the totals."""
        if not self.cfg.comfort:
            return totals
        ok = plan_comfort(cands, plan_dt).all(-1)  # (B, K)
        return np.where(ok | ~ok.any(1, keepdims=True), totals, -np.inf)

    def _ensemble(self, q0, totals0, scene, images, ego, cands, w, on) -> tuple[np.ndarray, np.ndarray]:
        """(B, K, 4) mean per-principle Q of the members and (B, K) pessimistic totals: the
        mean of the members' weighted totals minus ``pessimism`` times their std. ``scene``:
        the first member's encoding of ``images``."""
        from mpa.counterfactual.oracle import rank

        qs, tots, scenes = [q0], [totals0], [scene]
        for member, source in zip(self.others, self._scene_source):
            own = scenes[source] if source is not None else member.scene(images)
            scenes.append(own)
            qm = member(*own, ego, torch.as_tensor(cands)).double().numpy()
            qs.append(qm)
            tots.append(np.stack([rank(qm[i], w, on) for i in range(len(qm))]))
        tots = np.stack(tots)
        return np.mean(qs, 0), tots.mean(0) - self.cfg.pessimism * tots.std(0)

    def _guided(self, i, scene, ego, latent, waypoints, gen, wt, sample) -> np.ndarray:
        """(1, K, H, 2) candidates of world i sampled with gradient guidance on its weighted Q."""
        tokens, bev = scene[0][i : i + 1], scene[1][i : i + 1]
        f = ego[i : i + 1]

        def score(plans):  # weighted Q of every chain's predicted plan
            return self.value(tokens, bev, f, plans[None])[0] @ wt

        one = slice(i, i + 1)
        cands = self.adapter.sample(
            latent[one], f, waypoints[one], self.cfg.samples, gen, score, self.cfg.guidance, **sample
        )
        return cands.double().numpy()


def _same_encoder(a, b) -> bool:
    """Whether two Q models hold the same frozen encoder: the same settings and every tensor equal."""
    if a is None or b is None or a.cfg.encoder != b.cfg.encoder:
        return False
    sa, sb = a.encoder.state_dict(), b.encoder.state_dict()
    return sa.keys() == sb.keys() and all(sa[k].shape == sb[k].shape and torch.equal(sa[k], sb[k]) for k in sa)

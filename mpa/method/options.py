"""What an MPA agent's name means: the option grammar of ``mpa:BASE[+OPTION...]`` and the
frozen configuration it parses to (``MPAConfig``); ``mpa.method.agent`` acts on it.

Agent names: ``mpa:BASE[+OPTION...]``, e.g. ``mpa:ltf``, ``mpa:vad+no-adapter``,
``mpa:ltf+no-collision+k=10``. Options: ``no-adapter`` (candidates are the 21 augmentations of
the base plan), ``no-q`` (no value model: the adapter sample nearest the samples' mean is
driven), ``no-route|no-dist|no-collision|no-speed`` (drop a principle from the sum),
``k=N`` (samples), ``steps=N`` (DDIM steps), ``ddpm`` (DDPM sampling), ``guide=S`` (gradient
guidance on the weighted Q during sampling, scale S; selection stays argmax-Q), ``value=NAME`` /
``adapter=NAME`` (another Q / adapter checkpoint folder: looked up in the caller's model
folders first, then assets/mpa; the scaling studies use them), ``margin=M`` (the base plan
competes with the samples and is kept unless the best sample's weighted Q beats it by M),
``no-base`` (samples only, plain argmax), ``train_seed=N`` (the checkpoints of training seed N >= 1:
``ADAPTER-eN`` and ``VALUE-eN``, e.g. ``adapter-ltf-e1`` and ``value-e1``; 0, the default, is
``ADAPTER`` and ``VALUE``; with ``ensemble=N``, whose members are the Q model's seeds, the
adapter's only), ``PRINCIPLE=W`` (e.g. ``route=1``: that principle's
weight multiplier), ``ensemble=N`` (N Q models ``VALUE``, ``VALUE-e1``, ... read as one: their mean per
principle), ``pessimism=P`` (with an ensemble, rank by the mean minus P times the std of the
members' weighted totals), ``comfort`` (rank only the candidates that pass HUGSIM's comfort
checks, computed exactly from each plan (``mpa.metrics.hugsim.plan_comfort``), when any does;
nothing is learned), ``fallback`` (the braking check's fallback, a stop on the route as hard as
the vehicle can, ranked beside the samples: ``mpa.counterfactual.returns.braking_plans``),
``value2=NAME`` (a second family of Q models read with ``VALUE``'s as one ensemble: NAME,
NAME-e1, ... as many as ``VALUE``'s members, e.g. Q models with another scene encoder),
``paper`` (the paper's configuration: all four principles with the caller's
weights unscaled, plain argmax over K = 20 adapter samples, no base-plan fallback; later
options still apply, e.g. ``paper+k=40``).

Default selection (chosen on train-town validation scenes that are in no evaluation split,
docs/results.md): route multiplier 0 and margin 1. The learned route head rewards the adapter's
faster samples, which then collide; and the learned Q is least reliable far from the base plan,
so a sample must beat the base plan clearly (a conservative improvement step) to be driven.
The caller's weights (the selection config: 1 / 1 / 20 / 1) are multiplied by the agent's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.counterfactual.augment import AugmentConfig
from mpa.errors import InputError
from mpa.policies.models import POLICY_NAMES
from mpa.sim.rewards import PRINCIPLE_NAMES, PrincipleWeights, check_weights

BASES = POLICY_NAMES  # an MPA agent adapts one of the base policies
MAX_SAMPLES = 1000  # each sample is a denoising chain: bounds memory and time of one decision
MAX_INFERENCE_STEPS = 1000
MAX_GUIDANCE = 1000.0
MAX_ENSEMBLE = 16
MAX_TRAIN_SEED = 99


def check_train_seeds(seeds, what: str) -> tuple[int, ...]:
    """A non-empty list of training seeds 0..MAX_TRAIN_SEED as a tuple, else an InputError naming ``what``."""
    seeds = tuple(seeds)
    if not seeds or not all(0 <= n <= MAX_TRAIN_SEED for n in seeds):
        raise InputError(f"{what} must be 0..{MAX_TRAIN_SEED}, got {list(seeds)}")
    return seeds


WEIGHT_SCALE = (0.0, 1.0, 1.0, 1.0)  # the agent's multipliers of the caller's weights: no progress term
PAPER_SAMPLES = 20  # K of the paper's configuration
# augment=unsafe: the augmentations rank only in a world whose best own candidate's predicted
# collision return is below this: half the penalty of one doomed step (-gamma^T, T = 5, gamma = 0.9)
UNSAFE_COLLISION_Q = -0.5 * 0.9**5
AUGMENT_MODES = ("", "always", "unsafe")


# the option grammar of MPAConfig.parse, besides "paper", "no-PRINCIPLE" and "PRINCIPLE=W":
# an option name -> the config fields it sets (flags) or the field its value goes to
FLAG_OPTIONS = {
    "no-adapter": {"adapter": False},
    "no-q": {"value": False},
    "no-base": {"margin": None},
    "comfort": {"comfort": True},
    "augment": {"augment": "always"},
    "augment=unsafe": {"augment": "unsafe"},
    "fallback": {"fallback": True},
    "ddpm": {"scheduler": "ddpm"},
    "ddim": {"scheduler": "ddim"},
}
COUNT_OPTIONS = {"k": "samples", "steps": "inference_steps", "ensemble": "ensemble", "train_seed": "train_seed"}
FOLDER_OPTIONS = {"value": "value_name", "value2": "value2_name", "adapter": "adapter_name"}
NUMBER_OPTIONS = {"guide": "guidance", "margin": "margin", "pessimism": "pessimism"}


def known_options() -> list[str]:
    """Every option ``MPAConfig.parse`` reads, as a user would write it."""
    return (
        ["paper", *FLAG_OPTIONS]
        + [f"no-{p}" for p in PRINCIPLE_NAMES]
        + [f"{k}=N" for k in COUNT_OPTIONS]
        + [f"{k}=NAME" for k in FOLDER_OPTIONS]
        + [f"{k}=X" for k in NUMBER_OPTIONS]
        + [f"{p}=W" for p in PRINCIPLE_NAMES]
    )


@dataclass(frozen=True)
class MPAConfig:
    base: str = "ltf"
    samples: int = 20
    adapter: bool = True
    value: bool = True
    enabled: tuple[bool, bool, bool, bool] = (True, True, True, True)
    weights: tuple[float, float, float, float] = WEIGHT_SCALE
    inference_steps: int | None = None
    scheduler: str | None = None
    guidance: float = 0.0  # gradient guidance on Q during sampling (0: off)
    value_name: str = "value"  # the Q checkpoint folder (model folders, then assets/mpa)
    # a second Q family read with value_name's in one ensemble (its members as many as value_name's)
    value2_name: str = ""
    adapter_name: str | None = None  # the adapter checkpoint folder; None: adapter-BASE
    margin: float | None = 1.0  # None: samples only; else the base plan competes, samples need +margin
    ensemble: int = 1  # Q models read as one: VALUE, VALUE-e1 .. VALUE-e{N-1} (1: VALUE alone)
    pessimism: float = 0.0  # with an ensemble: rank by mean - pessimism * std of the weighted totals
    train_seed: int = 0  # the checkpoints of this training seed: ADAPTER-eN and VALUE-eN (0: ADAPTER, VALUE)
    comfort: bool = False  # rank only the comfortable candidates (HUGSIM's checks of each plan) when any is
    # the 21 augmentations of the base plan ranked beside the adapter's samples (among them the
    # near-stop scale 0.1, which the samples lack: docs/method.md, "Candidates that can stop"):
    # "always", or "unsafe" (only where the Q model finds no safe sample: UNSAFE_COLLISION_Q)
    augment: str = ""
    # the braking check's own fallback (stop on the route as hard as the vehicle can) ranked beside
    # the samples: the plan that keeps a state the check calls safe safe (docs/method.md)
    fallback: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.base not in BASES:
            raise InputError(f"unknown MPA base policy {self.base!r}; known: {', '.join(BASES)}")
        if not 1 <= self.samples <= MAX_SAMPLES:
            raise InputError(f"MPA samples k must be 1..{MAX_SAMPLES}, got {self.samples}")
        if self.inference_steps is not None and not 1 <= self.inference_steps <= MAX_INFERENCE_STEPS:
            raise InputError(f"MPA denoising steps must be 1..{MAX_INFERENCE_STEPS}, got {self.inference_steps}")
        if not (np.isfinite(self.guidance) and 0 <= self.guidance <= MAX_GUIDANCE):
            raise InputError(f"MPA guidance scale must be a finite number in [0, {MAX_GUIDANCE}], got {self.guidance}")
        if len(self.weights) != 4 or not all(np.isfinite(self.weights)) or min(self.weights) < 0:
            raise InputError(f"MPA weights must be 4 finite non-negative numbers, got {self.weights}")
        if self.margin is not None and not (np.isfinite(self.margin) and self.margin >= 0):
            raise InputError(f"MPA margin must be a finite number >= 0, got {self.margin}")
        if not self.adapter and not self.value:
            raise InputError("an MPA agent without adapter and without Q is the base policy: use its name")
        if not 1 <= self.ensemble <= MAX_ENSEMBLE:
            raise InputError(f"MPA ensemble size must be 1..{MAX_ENSEMBLE}, got {self.ensemble}")
        if not (np.isfinite(self.pessimism) and 0 <= self.pessimism <= MAX_GUIDANCE):
            raise InputError(f"MPA pessimism must be a finite number in [0, {MAX_GUIDANCE}], got {self.pessimism}")
        if self.pessimism and self.members < 2:
            raise InputError("MPA pessimism needs an ensemble of at least 2 Q models (ensemble=N or value2=NAME)")
        if not 0 <= self.train_seed <= MAX_TRAIN_SEED:
            raise InputError(f"MPA train_seed must be 0..{MAX_TRAIN_SEED}, got {self.train_seed}")
        if self.members > 1 and self.guidance:
            raise InputError("MPA gradient guidance uses one Q model: not with ensemble=N or value2=NAME")
        if self.value2_name and not self.value:
            raise InputError("MPA value2 adds Q models: not with no-q")
        if self.augment not in AUGMENT_MODES:
            raise InputError(f"MPA augment must be one of {AUGMENT_MODES[1:]}, got {self.augment!r}")
        if self.fallback and not self.value:
            raise InputError("MPA fallback adds a candidate for the Q model to rank: not with no-q")
        if self.augment and not (self.adapter and self.value):
            raise InputError(
                "MPA augment adds the base plan's augmentations to the adapter's samples for the Q model"
                " to rank: not with no-adapter (they are the candidates already) or no-q"
            )

    @staticmethod
    def parse(name: str, seed: int = 0) -> MPAConfig:
        if not name.startswith("mpa:"):
            raise InputError(f"not an MPA agent name: {name!r} (expected mpa:BASE[+OPTION...])")
        base, *opts = name[4:].split("+")
        kw: dict = {"base": base, "seed": seed}
        enabled = [True] * 4
        weights = list(WEIGHT_SCALE)
        for o in opts:
            key, _, val = o.partition("=")
            if o == "paper":
                kw.update(samples=PAPER_SAMPLES, margin=None)
                weights = [1.0] * 4
            elif o in FLAG_OPTIONS:
                kw.update(FLAG_OPTIONS[o])
            elif o.startswith("no-") and o[3:] in PRINCIPLE_NAMES:
                enabled[PRINCIPLE_NAMES.index(o[3:])] = False
            elif key in COUNT_OPTIONS and val.isdigit():
                kw[COUNT_OPTIONS[key]] = int(val)
            elif key in FOLDER_OPTIONS and _is_folder_name(val):
                kw[FOLDER_OPTIONS[key]] = val
            elif key in NUMBER_OPTIONS or (key in PRINCIPLE_NAMES and val):
                try:
                    number = float(val)
                except ValueError:
                    raise InputError(f"{key}= needs a number in {name!r}") from None
                if key in NUMBER_OPTIONS:
                    kw[NUMBER_OPTIONS[key]] = number
                else:
                    weights[PRINCIPLE_NAMES.index(key)] = number
            else:
                raise InputError(f"unknown MPA option {o!r} in {name!r}; known: {', '.join(known_options())}")
        if not any(enabled):
            raise InputError(f"{name!r} disables every principle")
        return MPAConfig(**kw, enabled=tuple(enabled), weights=tuple(weights))

    @property
    def adapter_folder(self) -> str:
        """The adapter checkpoint's folder name (the training seed's member of ``adapter_name``)."""
        return member_name(self.adapter_name or f"adapter-{self.base}", self.train_seed)

    @property
    def members(self) -> int:
        """How many Q models are read as one: ``ensemble`` of each family (``value``, ``value2``)."""
        return self.ensemble * (2 if self.value2_name else 1)

    @property
    def value_folders(self) -> list[str]:
        """The Q checkpoints' folder names: an ensemble's members (its seeds), else the training
        seed's; with ``value2``, that family's the same way after them."""
        names = [self.value_name, self.value2_name] if self.value2_name else [self.value_name]
        if self.train_seed and self.ensemble == 1:
            return [member_name(n, self.train_seed) for n in names]
        return [member_name(n, i) for n in names for i in range(self.ensemble)]


def candidate_names(agent: str, k: int) -> list[str] | None:
    """What each of the ``k`` candidates of an MPA agent's decisions is, in order: "base plan"
    (with the margin), "sample N", "fallback: braking on the route" (``fallback``),
    "augmentation xS +R deg" (``no-adapter``, ``augment``); an
    oracle around an MPA agent ranks that agent's candidates. None for another agent, or when
    ``k`` is not the agent's count (a record of other code)."""
    # an oracle family's name is "oracle[-VARIANT]:AGENT"
    name = agent.split(":", 1)[1] if agent.startswith("oracle") and ":" in agent else agent
    if not name.startswith("mpa:"):
        return None
    try:
        cfg = MPAConfig.parse(name)
    except InputError:
        return None
    aug = AugmentConfig()
    augmentations = [f"augmentation x{s:g} {r:+g} deg" for r in aug.rotations_deg for s in aug.scales]
    names = ["base plan"] if cfg.value and cfg.margin is not None else []
    names += [f"sample {i + 1}" for i in range(cfg.samples)] if cfg.adapter else augmentations
    names += ["fallback: braking on the route"] if cfg.fallback else []
    names += augmentations if cfg.augment else []
    return names if len(names) == k else None


def weight_options(weights) -> str:
    """The options that make ``mpa:BASE+paper`` select with the principle ``weights`` (route,
    dist, collision, speed) where the caller passes the default ones (the episode runner's
    1 / 1 / 20 / 1): each weight as a multiplier of its default, '' for the defaults. They go
    after ``+paper``, which resets the multipliers to 1."""
    w = check_weights(weights)
    default = PrincipleWeights.default_tuple()
    return "".join(f"+{n}={x / d!r}" for n, x, d in zip(PRINCIPLE_NAMES, w, default) if x != d)


def paper_weights(name: str, weights) -> str:
    """An agent name (or options) with ``weight_options(weights)`` right after ``+paper``, so the
    paper's configuration selects with the weights its a* was chosen with; names without
    ``+paper`` keep their own weighting. Idempotent."""
    if "+paper" not in name:
        return name
    head, _, rest = name.partition("+paper")
    options = weight_options(weights)
    if rest.startswith(options):  # already there: the same name again
        return name
    return f"{head}+paper{options}{rest}"


def member_name(name: str, index: int) -> str:
    """Member ``index`` of a family of checkpoints trained with seeds seed, seed+1, ...: NAME, NAME-e1, ..."""
    return f"{name}-e{index}" if index else name


def _is_folder_name(name: str) -> bool:
    """A plain folder name (no path separators, no dots): option values never address paths."""
    return bool(name) and name.replace("-", "").replace("_", "").isalnum()

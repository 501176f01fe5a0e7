"""The configuration of a reproduce run and the names of what it makes: its checkpoints (the Q
models' and adapters' members, the baselines' epoch snapshots), its data folders, which of them
are still missing, and the settings a run must keep to go on."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from mpa.counterfactual.returns import TAIL_COUNTS, check_tail_counts
from mpa.errors import InputError
from mpa.evaluation.benchmark import BenchmarkConfig
from mpa.registry import BASE_POLICIES, BASELINES
from mpa.sim.rewards import PrincipleWeights, check_weights

# the MPA variants the validation chooses between (options appended to mpa:BASE): the code's
# default (no progress term, margin 1), the paper's configuration, and other margins
SELECTION_CANDIDATES = ("", "+paper", "+margin=0", "+margin=3")


STEPS = ("data", "models", "onpolicy", "selection", "benchmark")  # the run's steps, in order (``until``)


DAGGER_VALUE = "value-dagger"  # the Q model trained on the expert and the on-policy data


FINAL_VALUE = "value-final"  # the Q model on all of the run's data with the within-state loss


# with --perception: the geometric BEV perception and the Q models that read the scene through it
PERCEPTION = "perception"


BEV_VALUE = "value-bev"  # on the data of the last round's Q models, as they were trained


BEV_FINAL_VALUE = "value-bev-final"  # then as the final Q models (whole states, within-state loss)


# their twins with LTF's encoder, trained the same way on the same (this machine's) data: what
# separates the encoder's effect from that of data generated again (docs/method.md)
TWIN_VALUE, TWIN_FINAL_VALUE = "value-twin", "value-twin-final"


# with --fallback-round: the final Q models fine-tuned on a round driven by the paper's
# configuration with the braking check's stop among its candidates (+fallback), the states where
# the stop is the way out (docs/method.md, "Candidates that can stop")
FALLBACK_VALUE = "value-final-fb"


FALLBACK_DRIVER = f"+paper+value={FINAL_VALUE}+fallback"


# (first stage, second stage, encoder folder under models: "" is LTF's) of the --perception Q models
PERCEPTION_FAMILIES = ((BEV_VALUE, BEV_FINAL_VALUE, PERCEPTION), (TWIN_VALUE, TWIN_FINAL_VALUE, ""))


MAX_ONPOLICY_ROUNDS = 8


def dagger_value(round_: int) -> str:
    """The Q model of on-policy round ``round_`` (1, 2, ...): value-dagger, value-dagger2, ..."""
    return DAGGER_VALUE if round_ == 1 else f"{DAGGER_VALUE}{round_}"


def onpolicy_folder(round_: int, base: str) -> str:
    """The data folder (under OUT/data) of on-policy round ``round_`` of ``base``."""
    return f"onpolicy-{base}" if round_ == 1 else f"onpolicy{round_}-{base}"


def fallback_folder(base: str) -> str:
    """The data folder (under OUT/data) of ``base``'s fallback round."""
    return f"onpolicy-fallback-{base}"


def value_names(cfg: ReproduceConfig, first: str = "value") -> list[str]:
    """The Q checkpoints: ``first`` and the other members (``mpa:BASE+ensemble=N``, ``+train_seed=N``)."""
    from mpa.method.options import member_name

    return [member_name(first, i) for i in range(cfg.members)]


def adapter_names(cfg: ReproduceConfig, base: str) -> list[str]:
    """The adapters of ``base``: adapter-BASE and one per further training seed (``+train_seed=N``)."""
    from mpa.method.options import member_name

    return [member_name(f"adapter-{base}", i) for i in range(cfg.members)]


@dataclass(frozen=True)
class ReproduceConfig:
    bases: tuple[str, ...] = BASE_POLICIES
    baselines: tuple[str, ...] = BASELINES
    train_scenes: int = 30  # training-split scenes whose counterfactual data trains every model
    train_adversarial_scenes: int = 20  # train_adversarial scenes added to them (0: none)
    train_scene_dirs: tuple[str, ...] = ()  # these scene folders instead (tests, small runs)
    horizon: int = 5
    tail: int = 0  # braking-check steps of every return (mpa.counterfactual.returns; 0: T-step returns alone)
    tail_counts: str = TAIL_COUNTS[0]  # what makes the check's fallback collide (mpa.counterfactual.returns)
    # the principle weights (route, dist, collision, speed) of a* (the adapters' and the policy
    # baselines' target) and of the paper configuration's selection: one knob, as the paper has it
    weights: tuple[float, float, float, float] = PrincipleWeights.default_tuple()
    beams: int = 2
    frame_stride: int = 16
    adapter_epochs: int = 60
    value_epochs: int = 8
    value_collision_weight: float = 10.0
    # every MPA model trained with seeds seed, seed+1, ...: value, value-e1, ... (the Q ensemble's
    # members) and adapter-BASE, adapter-BASE-e1, ...; the main table's MPA rows use each pair
    # (mpa:BASE+train_seed=N) so their intervals hold the spread between trainings
    members: int = 3
    # the baselines' training budget, in epochs: about the minutes of MPA's per training seed (an
    # adapter and its three Q models, docs/benchmarks.md) for bc-safe and diffusion; the
    # validation chooses among the budget and the snapshots after fewer epochs
    baseline_epochs: int = 70
    baseline_snapshots: tuple[int, ...] = (20, 40)
    onpolicy: bool = True  # a round of on-policy data and the Q models trained on it (value-dagger)
    # the options of the MPA agent that drives the on-policy rounds (mpa:BASE+...; "": the default
    # variant): one for every round, or one per round, the last driving the rounds after it
    onpolicy_agent: tuple[str, ...] = ("+paper",)
    # DAgger rounds: round R >= 2 is driven by that agent with round R-1's Q model, whose
    # successor learns on the expert data and on every round's states so far
    onpolicy_rounds: int = 1
    onpolicy_stride: int = 4  # a state every this many steps of its drive
    # the final Q models (value-final, -e1, ...; with on-policy rounds): the last round's Q
    # models (the same training seed each) trained on, on the expert data and every round's, for
    # final_value_epochs more epochs at final_value_lr, on whole states with this weight on the
    # loss of the differences within a state (QModel.grouped_losses). The configuration measured
    # on validation states (docs/method.md); weight 0: no final Q models
    final_value_within_state_weight: float = 4.0
    final_value_epochs: int = 6
    final_value_lr: float = 5e-4
    # a second family of Q models whose frozen scene encoder is the geometric BEV perception
    # (mpa.policies.perception, trained here on the expert data of the training scenes) instead
    # of LTF's, trained on the same data with the same two stages as value-dagger-R and
    # value-final: only the scene input differs (docs/method.md, "What the Q model sees")
    perception: bool = False
    perception_epochs: int = 15
    # after the final Q models: one more on-policy round of each base driven by FALLBACK_DRIVER
    # (data/onpolicy-fallback-BASE) and value-final-fb, -e1, ..., each final member fine-tuned on
    # its data and those rounds for fallback_value_epochs at final_value_lr (whole states)
    fallback_round: bool = False
    fallback_value_epochs: int = 2
    selection_candidates: tuple[str, ...] = SELECTION_CANDIDATES
    validation_seeds: tuple[int, ...] = (0,)
    validation_limit: int = 0  # at most this many validation scenes (0: all)
    validation_scenes: tuple[tuple[str, str, str], ...] = ()  # (id, path, split) instead of the split
    max_steps: int = 200
    benchmark: BenchmarkConfig = field(default_factory=BenchmarkConfig)
    workers: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", check_weights(self.weights, "reproduce weights"))
        unknown = [b for b in self.bases if b not in BASE_POLICIES]
        if unknown:
            raise InputError(f"unknown base policies {unknown}; known: {', '.join(BASE_POLICIES)}")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise InputError(f"unknown baselines {unknown}; known: {', '.join(BASELINES)}")
        if not self.selection_candidates:
            raise InputError("the selection needs at least one candidate")
        check_tail_counts(self.tail_counts, "tail_counts (--tail-counts)")
        snaps = tuple(sorted(set(self.baseline_snapshots)))
        if any(not 1 <= e < self.baseline_epochs for e in snaps):
            raise InputError(
                f"baseline_snapshots {list(snaps)}: each must be 1..{self.baseline_epochs - 1} "
                f"(fewer than baseline_epochs, {self.baseline_epochs})"
            )
        object.__setattr__(self, "baseline_snapshots", snaps)
        if self.members < 1:
            raise InputError(f"members (training seeds) must be >= 1, not {self.members}")
        w = self.final_value_within_state_weight
        if not (isinstance(w, (int, float)) and 0 <= w < float("inf")):
            raise InputError(f"final_value_within_state_weight must be a finite number >= 0, not {w!r}")
        if self.final_value_epochs < 1 or not 0 < self.final_value_lr < float("inf"):
            raise InputError(
                f"final_value_epochs must be >= 1 and final_value_lr a positive number, not "
                f"{self.final_value_epochs!r} / {self.final_value_lr!r}"
            )
        if self.perception and not has_final_values(self):
            raise InputError("perception: its Q models follow the final ones (on-policy rounds and final Q models)")
        if self.fallback_round and not has_final_values(self):
            raise InputError(
                "fallback_round: its round drives with the final Q models (on-policy rounds, final Q models)"
            )
        if self.fallback_value_epochs < 1:
            raise InputError(f"fallback_value_epochs must be >= 1, not {self.fallback_value_epochs}")
        if self.perception_epochs < 1:
            raise InputError(f"perception_epochs must be >= 1, not {self.perception_epochs}")
        if self.onpolicy_stride < 1:
            raise InputError(f"onpolicy_stride must be >= 1, not {self.onpolicy_stride}")
        if not 1 <= self.onpolicy_rounds <= MAX_ONPOLICY_ROUNDS:
            raise InputError(f"onpolicy_rounds must be 1..{MAX_ONPOLICY_ROUNDS}, not {self.onpolicy_rounds}")
        agents = _as_drivers(self.onpolicy_agent)
        object.__setattr__(self, "onpolicy_agent", agents)
        if not agents or len(agents) > self.onpolicy_rounds:
            raise InputError(
                f"onpolicy_agent: {len(agents)} drivers for {self.onpolicy_rounds} on-policy rounds; give one for "
                "every round or one per round"
            )
        for r, options in enumerate(agents, start=1):
            if options and not options.startswith("+"):
                raise InputError(f"onpolicy_agent holds MPA options such as '+paper', not {options!r}")
            drives_later = r > 1 or (r == len(agents) and self.onpolicy_rounds > 1)
            if "+value=" in options and drives_later:
                raise InputError(
                    f"onpolicy_agent {options!r} names a Q model: rounds after the first drive with the "
                    "previous round's"
                )

    def round_driver(self, round_: int) -> str:
        """The MPA options that drive on-policy round ``round_`` (1, 2, ...)."""
        return driver_of_round(self.onpolicy_agent, round_)


def _as_drivers(value) -> tuple[str, ...]:
    """The per-round drivers as a tuple (a run file of before per-round drivers holds one string)."""
    return (value,) if isinstance(value, str) else tuple(value)


def driver_of_round(agents, round_: int) -> str:
    agents = _as_drivers(agents)
    return agents[min(round_, len(agents)) - 1]


def quick_config(seed: int = 0, workers: int = 1, **overrides) -> ReproduceConfig:
    """The whole pipeline, small: 2 training scenes, short rollouts, 1-2 epochs, short episodes."""
    bench = BenchmarkConfig(
        seeds=(seed,), quick=True, max_steps=5, workers=workers, parts=("main",), seed=seed, ablation_limit=1
    )
    cfg = ReproduceConfig(
        train_scenes=2,
        train_adversarial_scenes=0,
        horizon=2,
        beams=1,
        frame_stride=40,
        adapter_epochs=1,
        value_epochs=1,
        final_value_epochs=1,
        perception_epochs=1,
        onpolicy_stride=40,
        members=2,
        baseline_epochs=2,
        baseline_snapshots=(1,),
        validation_seeds=(seed,),
        validation_limit=2,
        max_steps=5,
        benchmark=bench,
        workers=workers,
        seed=seed,
    )
    return replace(cfg, **overrides)


def has_final_values(cfg: ReproduceConfig) -> bool:
    """Whether the run trains the final Q models (after its on-policy rounds)."""
    return bool(cfg.onpolicy and cfg.final_value_within_state_weight)


def run_models(cfg: ReproduceConfig) -> list[str]:
    """Every checkpoint the run trains."""
    names = [n for b in cfg.bases for n in adapter_names(cfg, b)] + value_names(cfg) + list(cfg.baselines)
    for r in range(1, cfg.onpolicy_rounds + 1) if cfg.onpolicy else ():
        names += value_names(cfg, dagger_value(r))
    if has_final_values(cfg):
        names += value_names(cfg, FINAL_VALUE)
    if cfg.fallback_round:
        names += value_names(cfg, FALLBACK_VALUE)
    if cfg.perception:
        names += [PERCEPTION]
        for first, final, _ in PERCEPTION_FAMILIES:
            names += value_names(cfg, first) + value_names(cfg, final)
    return names


def untrained(models: Path, names: list[str]) -> list[str]:
    """The names among ``names`` without a finished checkpoint in ``models`` (one with its config)."""
    return [n for n in names if not (models / n / "config.json").is_file()]


def missing_models(out: Path, cfg: ReproduceConfig) -> list[str]:
    """The run's checkpoints still to train (a baseline trained for its budget, not chosen yet, counts as trained)."""
    models = out / "models"
    budget_trained = {n for n in cfg.baselines if not untrained(models / epochs_folder(cfg, name=n), [n])}
    return [n for n in untrained(models, run_models(cfg)) if n not in budget_trained]


# (epochs, snapshots) of a baseline that does not train for the run's budget: the -anchored rows
# imitate mostly their own plans and drift from them within epochs (docs/results.md: bc-safe
# with this target scored 70.9 on validation after 1 epoch, 65.9 after 3), so their validation
# chooses among 1, 3 and 10 epochs (never more than the run's budget: a --quick run's is 2)
BASELINE_SCHEDULES = {"ad-mlp-cf-anchored": (10, (1, 3)), "bc-safe-anchored": (10, (1, 3))}


def baseline_schedule(cfg: ReproduceConfig, name: str) -> tuple[int, tuple[int, ...]]:
    """The epochs a baseline trains for and the snapshots saved on the way."""
    if name not in BASELINE_SCHEDULES:
        return cfg.baseline_epochs, cfg.baseline_snapshots
    epochs, snapshots = BASELINE_SCHEDULES[name]
    epochs = min(epochs, cfg.baseline_epochs)
    return epochs, tuple(e for e in snapshots if e < epochs)


def epochs_folder(cfg: ReproduceConfig, epochs: int | None = None, name: str | None = None) -> str:
    """The models subfolder of the baselines after ``epochs`` (default: the budget of ``name``,
    else the run's) epochs."""
    budget = baseline_schedule(cfg, name)[0] if name else cfg.baseline_epochs
    return f"epochs-{budget if epochs is None else epochs}"


def baseline_epochs_choices(cfg: ReproduceConfig, name: str | None = None) -> tuple[int, ...]:
    """The epochs the validation chooses a baseline's checkpoint among (the snapshots, then the budget)."""
    epochs, snapshots = baseline_schedule(cfg, name) if name else (cfg.baseline_epochs, cfg.baseline_snapshots)
    return (*snapshots, epochs)


# the settings every dataset and model of a run depends on: a run goes on only with the same ones
FROZEN_SETTINGS = ("horizon", "tail", "tail_counts", "onpolicy_agent", "beams", "frame_stride", "weights", "seed")


def check_resume(path: Path, cfg: ReproduceConfig) -> None:
    """Refuse to go on with a run made with other data or a* settings (its finished parts would
    mix with new ones). Settings a run's file predates count as their defaults."""
    from mpa.storage.jsonfile import read_json

    if not path.is_file():
        return
    old = read_json(path, "reproduce configuration", kind=dict)
    problem = frozen_difference(old, json.loads(json.dumps(asdict(cfg), default=list)))
    if problem:
        raise InputError(f"{path}: {problem}; use a new --out")


def frozen_difference(old: dict, new: dict) -> str:
    """The first frozen setting in which two runs' reproduce.json differ ("" if none), e.g.
    "field 'tail': this run was made with 0, not 28". Settings a file predates count as their
    defaults; the on-policy drivers are compared for the rounds both runs have."""
    defaults = json.loads(json.dumps(asdict(ReproduceConfig()), default=list))  # tuples as lists, as in the files
    for key in FROZEN_SETTINGS:
        before, now = old.get(key, defaults[key]), new.get(key, defaults[key])
        if key == "onpolicy_agent":  # the drivers of the rounds both runs have (later ones are new)
            rounds = range(1, min(old.get("onpolicy_rounds", 1), new.get("onpolicy_rounds", 1)) + 1)
            before, now = ([driver_of_round(a, r) for r in rounds] for a in (before, now))
        if before != now:
            return f"field {key!r}: this run was made with {before!r}, not {now!r}"
    return ""

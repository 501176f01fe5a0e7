"""Agents by name: the one registry that the CLI, the evaluation presets, the viewer's agent
list and the HUGSIM bridge read.

    route-follower            privileged: follows the route with IDM on ground truth
    ad-mlp | ltf | vad        the base policies (``mpa.policies.models.POLICY_NAMES``), assets/policies/NAME
    ad-mlp-cf | bc-safe       baselines trained on counterfactual data, assets/policies/NAME
    ad-mlp-cf-anchored | bc-safe-anchored   the same, imitating the base plan where it is safe
    diffusion                 the diffusion-planner baseline, assets/policies/diffusion
    mpa:BASE[+OPTION...]      the MPA agent (``mpa.method.agent``), assets/mpa/{adapter-BASE, value}
                              (the variants the shipped run chose on validation: ``shipped_variants``)
    oracle:AGENT              the privileged oracle wrapped around any agent (``mpa.counterfactual.oracle``)
    oracle-tail:AGENT         the same, its values with the 28-step braking check (any collision or off-road)
    oracle-ahead:AGENT        the same, the check counting only what braking cannot avoid: the values
                              the run's Q models learn (``mpa reproduce --tail 28 --tail-counts obstacles_ahead``)

Every agent implements the protocol of ``mpa.agents.base``; every checkpoint is a folder with
``config.json`` and ``model.safetensors`` found in the ``models`` folders given, then in the
shipped assets (``mpa.resources``, ``MPA_ASSETS`` overrides)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mpa.agents.base import Agent
from mpa.errors import InputError, MPAError, UnknownName
from mpa.policies.models import POLICY_NAMES
from mpa.storage.names import check_name

BASE_POLICIES = POLICY_NAMES
# the base-policy architecture on counterfactual data (mpa.method.train.POLICY_BASELINE_SPECS)
POLICY_BASELINES = ("ad-mlp-cf", "ad-mlp-cf-anchored", "bc-safe", "bc-safe-anchored")
BASELINES = (*POLICY_BASELINES, "diffusion")
MPA_PREFIX, ORACLE_PREFIX = "mpa:", "oracle:"
ORACLE_TAIL_PREFIX = "oracle-tail:"  # the oracle whose values include the braking tail
ORACLE_AHEAD_PREFIX = "oracle-ahead:"  # the same, the tail counting agents ahead and obstacles only
ORACLE_PREFIXES = (ORACLE_PREFIX, ORACLE_TAIL_PREFIX, ORACLE_AHEAD_PREFIX)


@dataclass(frozen=True)
class AgentEntry:
    """A registered agent (or family, for the prefixed names): what builds it and which
    checkpoint folders it needs (relative to the asset folders)."""

    name: str
    kind: str  # privileged | policy | baseline | mpa | oracle
    checkpoints: tuple[str, ...]
    make: Callable[..., Agent]
    help: str


def _route_follower(name: str, seed: int, models: tuple) -> Agent:
    from mpa.agents.route_follower import RouteFollower

    return RouteFollower()


def _in_models(name: str, models: tuple) -> Path | None:
    """The first of the caller's model folders holding a checkpoint folder ``name``."""
    return next((Path(m) for m in models if (Path(m) / name / "config.json").is_file()), None)


def _policy(name: str, seed: int, models: tuple) -> Agent:
    from mpa.policies.agent import PolicyAgent

    # a baseline trained by `mpa reproduce` is found in its model folders first; base policies
    # are the shipped ones (reproduce does not retrain them)
    return PolicyAgent.from_name(name, _in_models(name, models) if name in POLICY_BASELINES else None)


def _diffusion(name: str, seed: int, models: tuple) -> Agent:
    import dataclasses

    from mpa.method.checkpoint import load_model
    from mpa.policies.agent import PolicyAgent, policy_assets

    folder = (_in_models(name, models) or policy_assets()) / name
    if not (folder / "config.json").is_file():
        raise InputError(f"no checkpoint for {name!r} in {folder}; train it with `mpa train baseline {name}`")
    model = load_model(folder, "diffusion-planner", device="cpu")
    model.cfg = dataclasses.replace(model.cfg, seed=seed)  # its sampling noise follows the episode seed
    return PolicyAgent(model)


def _mpa(name: str, seed: int, models: tuple) -> Agent:
    from mpa.method.agent import MPAAgent

    return MPAAgent.from_name(name, seed=seed, models=tuple(models))


def _oracle(name: str, seed: int, models: tuple) -> Agent:
    from mpa.counterfactual.oracle import OracleAgent

    return OracleAgent(make_agent(name[len(ORACLE_PREFIX) :], seed=seed, models=models), seed=seed)


def _braking_oracle(prefix: str, tail_counts: str) -> Callable[[str, int, tuple], Agent]:
    """The builder of an oracle family whose values carry the 28-step braking check."""

    def build(name: str, seed: int, models: tuple) -> Agent:
        from mpa.counterfactual.oracle import OracleAgent
        from mpa.counterfactual.returns import BRAKING_TAIL

        inner = make_agent(name[len(prefix) :], seed=seed, models=models)
        return OracleAgent(inner, seed=seed, tail=BRAKING_TAIL, tail_counts=tail_counts)

    return build


ENTRIES: dict[str, AgentEntry] = {
    "route-follower": AgentEntry(
        "route-follower", "privileged", (), _route_follower, "follows the route with IDM on ground truth"
    ),
    **{n: AgentEntry(n, "policy", (f"policies/{n}",), _policy, "base policy") for n in BASE_POLICIES},
    **{n: AgentEntry(n, "baseline", (f"policies/{n}",), _policy, "baseline") for n in POLICY_BASELINES},
    "diffusion": AgentEntry("diffusion", "baseline", ("policies/diffusion",), _diffusion, "diffusion planner baseline"),
}
FAMILIES: dict[str, AgentEntry] = {
    MPA_PREFIX: AgentEntry("mpa:BASE[+OPTION...]", "mpa", ("mpa/adapter-BASE", "mpa/value"), _mpa, "MPA"),
    ORACLE_PREFIX: AgentEntry("oracle:AGENT", "oracle", (), _oracle, "privileged oracle around an agent"),
    ORACLE_TAIL_PREFIX: AgentEntry(
        "oracle-tail:AGENT",
        "oracle",
        (),
        _braking_oracle(ORACLE_TAIL_PREFIX, "collision_or_off_road"),
        "the oracle with T-step returns plus the braking tail",
    ),
    ORACLE_AHEAD_PREFIX: AgentEntry(
        "oracle-ahead:AGENT",
        "oracle",
        (),
        _braking_oracle(ORACLE_AHEAD_PREFIX, "obstacles_ahead"),
        "the oracle with the braking tail counting only agents ahead and obstacles (the run's Q targets)",
    ),
}


def known_agents() -> list[str]:
    return [*ENTRIES, *(e.name for e in FAMILIES.values())]


def entry(name: str) -> AgentEntry:
    """The registry entry of an agent name (an UnknownName error naming the known ones)."""
    check_name(name, "agent name")
    if name in ENTRIES:
        return ENTRIES[name]
    for prefix, e in FAMILIES.items():
        if name.startswith(prefix):
            return e
    raise UnknownName(f"unknown agent {name!r}; known: {', '.join(known_agents())}")


def make_agent(name: str, seed: int = 0, models: tuple = ()) -> Agent:
    """A fresh agent by name (its checkpoints loaded; ``models``: folders searched for the MPA
    and baseline checkpoints before assets/)."""
    return entry(name).make(name, seed, tuple(models))


SHIPPED_SELECTION = "mpa/selection.json"  # under assets/: the shipped run's choices (bench.ship_models)
SHIPPED_VARIANTS = {"chosen": "validated", "paper_chosen": "paper"}  # its fields -> what they name
# the options of each variant's second row, chosen in the second round of validation
# (docs/results.md); each stands beside its own row in the tables, which stays as first chosen
DEFAULT_SECOND_ROW = "+augment=unsafe"  # the validated variant, ranking augmentations where no candidate is safe
PAPER_SECOND_ROW = "+comfort"  # the paper's configuration, ranking only comfortable candidates
# the paper's configuration ranking with the pessimistic ensemble of the three training seeds' Q
# models instead of its own seed's one: a third row, which tests whether the single Q model is
# what makes that row's scores on the unseen town differ so much between training seeds
PAPER_ENSEMBLE_ROW = "+ensemble=3+pessimism=1"
# the validated variant with the perception's Q models read beside its own as one ensemble: a
# third row, chosen in a fourth round of validation after a diagnosis on the evaluation splits
# (the cut-ins; docs/results.md), which stands beside the frozen row and does not replace it
DEFAULT_THIRD_ROW = "+value2=value-bev-final"
# the paper's configuration (all four principles, argmax over its K = 20 samples, no base plan)
# with the same two families as one pessimistic ensemble of six, ranking only comfortable
# candidates: its third row, chosen in the same round
PAPER_THIRD_ROW = "+comfort+ensemble=3+pessimism=1+value2=value-bev-final"


def shipped_variants() -> dict[str, str]:
    """The MPA options that the run whose models ship chose on its validation split, as
    {"validated": "+ensemble=3+...", "paper": "+paper+..."} (the benchmark's two MPA rows, so
    that ``mpa:BASE`` + each is the agent the tables report); {} when no selection ships. A
    FormatError names the file and field of a selection that is not one."""
    from mpa.resources import assets_root
    from mpa.storage.jsonfile import read_json

    path = Path(assets_root()) / SHIPPED_SELECTION
    if not path.is_file():
        return {}
    raw = read_json(path, "shipped MPA selection", kind=dict)
    return {what: check_variant(raw.get(field), path, field) for field, what in SHIPPED_VARIANTS.items()}


def check_variant(options, path, field: str) -> str:
    """``options`` if they are MPA options an agent name can carry ("" or "+..."), else a
    FormatError naming ``path`` and ``field``."""
    from mpa.errors import FormatError
    from mpa.method.options import MPAConfig

    if not isinstance(options, str) or (options and not options.startswith("+")):
        raise FormatError(path, field, f"expected MPA options such as '+paper', got {options!r:.80}")
    try:
        check_name(f"{MPA_PREFIX}{BASE_POLICIES[0]}{options}", "agent name")
        MPAConfig.parse(f"{MPA_PREFIX}{BASE_POLICIES[0]}{options}")
    except MPAError as exc:
        raise FormatError(path, field, str(exc)) from None
    return options


def installed_agents() -> list[str]:
    """The agents whose checkpoints are installed: the privileged driver, base policies,
    baselines, and MPA for every base with an adapter (and the Q model), as ``mpa:BASE`` and as
    each shipped variant (``shipped_variants``) whose checkpoints are all there, each also with
    its second row's option (``DEFAULT_SECOND_ROW``, ``PAPER_SECOND_ROW``), the validated variant
    also with ``DEFAULT_THIRD_ROW`` and the paper variant with ``PAPER_ENSEMBLE_ROW`` and
    ``PAPER_THIRD_ROW``."""
    from mpa.method.options import MPAConfig
    from mpa.resources import assets_root

    root = assets_root()

    def have(folder: str) -> bool:
        return (Path(root) / folder / "config.json").is_file()

    names = [n for n, e in ENTRIES.items() if all(have(c) for c in e.checkpoints)]
    bases = [b for b in BASE_POLICIES if have(f"mpa/adapter-{b}")]
    if have("mpa/value"):
        names += [f"{MPA_PREFIX}{b}" for b in bases]
    shipped = shipped_variants()
    seconds = [
        ("validated", DEFAULT_SECOND_ROW),
        ("validated", DEFAULT_THIRD_ROW),
        ("paper", PAPER_SECOND_ROW),
        ("paper", PAPER_ENSEMBLE_ROW),
        ("paper", PAPER_THIRD_ROW),
    ]
    rows = [*shipped.values(), *(shipped[v] + extra for v, extra in seconds if v in shipped)]
    for options in dict.fromkeys(rows):
        for b in bases:
            cfg = MPAConfig.parse(f"{MPA_PREFIX}{b}{options}")
            needed = ([cfg.adapter_folder] if cfg.adapter else []) + (list(cfg.value_folders) if cfg.value else [])
            if options and all(have(f"mpa/{n}") for n in needed):
                names.append(f"{MPA_PREFIX}{b}{options}")
    return names

"""Named evaluation sets: the agents and splits of each of the paper's tables and studies.
``quick`` variants keep a few scenes per split and one seed so every table has a small version."""

from __future__ import annotations

from mpa.errors import InputError
from mpa.registry import BASE_POLICIES as BASES
from mpa.registry import (
    BASELINES,
    DEFAULT_SECOND_ROW,
    DEFAULT_THIRD_ROW,
    PAPER_ENSEMBLE_ROW,
    PAPER_SECOND_ROW,
    PAPER_THIRD_ROW,
)
from mpa.sim.rewards import PrincipleWeights, check_weights

# Table 3: the paper's configuration (+paper: four principles, argmax over K = 20 samples) with
# one part removed: the adapter (candidates: augmentations of the base plan), the Q model (the
# sample nearest the samples' mean) or one principle; the base policies are rows too, for the
# paired differences to them
ABLATION_OPTIONS = ("", "+no-adapter", "+no-q", "+no-route", "+no-dist", "+no-collision", "+no-speed")


def selection_oracle(base: str, weights=None) -> str:
    """The upper bound of MPA's selection: the candidates it ranks (its K adapter samples and the
    base plan) scored by the simulator's true returns, argmax, with the principle ``weights``
    (route, dist, collision, speed; default the paper's). The route multiplier is always named:
    MPA's default variant leaves progress out."""
    from mpa.method.options import weight_options

    w = check_weights(PrincipleWeights.default_tuple() if weights is None else weights)
    default = PrincipleWeights.default_tuple()
    others = weight_options((default[0], *w[1:]))
    return f"oracle:mpa:{base}+route={w[0] / default[0]:g}{others}"


def braking_oracle(oracle: str, tail: int, tail_counts: str) -> str | None:
    """The selection oracle ``oracle`` (``oracle:mpa:...``) with the values a run's Q models
    learn when their returns carry the braking check (``--tail 28``): ``oracle-ahead:`` for
    ``tail_counts`` obstacles_ahead, ``oracle-tail:`` for collision_or_off_road. None without
    the check, or for a tail length no oracle family has."""
    from mpa.counterfactual.returns import BRAKING_TAIL, check_tail_counts
    from mpa.registry import ORACLE_AHEAD_PREFIX, ORACLE_PREFIX, ORACLE_TAIL_PREFIX

    check_tail_counts(tail_counts)
    if tail != BRAKING_TAIL or not oracle.startswith(ORACLE_PREFIX + "mpa:"):
        return None
    family = ORACLE_AHEAD_PREFIX if tail_counts == "obstacles_ahead" else ORACLE_TAIL_PREFIX
    return family + oracle[len(ORACLE_PREFIX) :]


def main_agents() -> list[str]:
    """The base policies, MPA in its validated default and in the paper's configuration
    (``+paper``: both rows are reported), each beside its second row (``DEFAULT_SECOND_ROW``,
    ``PAPER_SECOND_ROW``: chosen in a second round of validation), the validated variant with a
    second family of Q models (``DEFAULT_THIRD_ROW``, a fourth round), the paper's configuration
    with the ensemble of Q models (``PAPER_ENSEMBLE_ROW``) and with both families
    (``PAPER_THIRD_ROW``, the same round), the baselines, and the
    privileged references: the oracle over MPA's own candidates for every base, and over 21
    augmentations of ltf's plan."""
    return [
        *BASES,
        *(f"mpa:{b}" for b in BASES),
        *(f"mpa:{b}{DEFAULT_SECOND_ROW}" for b in BASES),
        *(f"mpa:{b}{DEFAULT_THIRD_ROW}" for b in BASES),
        *(f"mpa:{b}+paper" for b in BASES),
        *(f"mpa:{b}+paper{PAPER_SECOND_ROW}" for b in BASES),
        *(f"mpa:{b}+paper{PAPER_ENSEMBLE_ROW}" for b in BASES),
        *(f"mpa:{b}+paper{PAPER_THIRD_ROW}" for b in BASES),
        *BASELINES,
        *(selection_oracle(b) for b in BASES),
        "oracle:ltf",
    ]


def ablation_agents(bases=BASES) -> list[str]:
    return [*bases, *(f"mpa:{b}+paper{o}" for b in bases for o in ABLATION_OPTIONS)]


PRESETS = {
    # Tables 1 and 2 (+ the privileged reference row)
    "main": {"agents": main_agents, "splits": ("in_domain", "unseen", "safety_critical")},
    # Table 3 and the appendix ablations: adapter and each principle, for every base policy
    "ablations": {"agents": ablation_agents, "splits": ("unseen", "safety_critical")},
    # inference samples K, and guidance: none (adapter samples, no Q), Q-argmax, gradient
    # guidance on Q during sampling + argmax (the agents of `mpa study samples|guidance`)
    "samples": {"agents": lambda: _study_agents("samples"), "splits": ("unseen", "safety_critical")},
    "guidance": {"agents": lambda: _study_agents("guidance"), "splits": ("unseen", "safety_critical")},
}


def _study_agents(name: str) -> list[str]:
    from mpa.evaluation.studies import STUDIES, agent_for

    return [agent_for(name, "ltf", v) for v in STUDIES[name].values]


def preset(name: str) -> tuple[list[str], list[str]]:
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    p = PRESETS[name]
    return list(p["agents"]()), list(p["splits"])

"""``mpa reproduce``: every model and every table from today's code, in one resumable run.

    OUT/
      data/BASE/            counterfactual data of each base policy on the training scenes
                            (nominal ``train`` scenes and adversarial ``train_adversarial`` ones)
      models/adapter-BASE/  the residual adapter of each base
      models/value/         the Q model, on the data of every base (value-e1, ...: ensemble members)
      models/epochs-E/BASELINE/  ad-mlp-cf, bc-safe, diffusion on the same data: each trained for
                            the budget (``baseline_epochs``, E), snapshots after fewer epochs
      models/BASELINE/      the snapshot the validation chose (``select_baselines``)
      data/onpolicy-BASE/   on-policy data (DAgger): mpa:BASE+paper with the models above drives
                            the training scenes; the candidates it ranks, scored by the simulator
      models/value-dagger/  the Q model on both kinds of data (value-dagger-e1, ...: members)
      data/onpolicyR-BASE/  with --onpolicy-rounds: round R (2, 3, ...) driven with round R-1's
      models/value-daggerR/ Q model, and the Q model on the expert data and rounds 1..R
      models/value-final/   the final Q models: from scratch on the expert data and every round,
                            on whole states with the within-state loss (value-final-e1, ...)
      data/expert/          with --perception: the expert dataset of the training scenes (cameras,
      models/perception/    true BEV rasters) and the geometric BEV perception trained on it
      models/value-bev/     Q models that read the scene through that perception, trained on the
      models/value-bev-final/  data and in the two stages value-dagger-R and value-final were;
      models/value-twin[-final]/  the same with LTF's encoder (the encoder's effect alone)
      validation/           the selection candidates on the validation split (an eval folder)
      selection.json        the choice (the MPA options of the validated row) and its evidence
      validation-baselines/ the baselines' snapshots on the validation split; baseline_selection.json
                            the epochs chosen for each baseline and the evidence
      benchmark/            `mpa benchmark` with these models, run once the choice is frozen
      reproduce.json        the configuration

Every step skips what a previous run finished (a dataset with its manifest, a checkpoint with
its config, finished episodes, a written selection), so an interrupted run goes on where it
stopped. Every checkpoint records its provenance (``mpa.provenance``): the commit, the command,
the hashes of the data manifests it was trained on, its seed and its training time. The base
policies are the shipped ones; everything built on them is rebuilt here.

The protocol: every choice is made on the ``validation`` split (training town, scenes no model
trains on and no evaluation split holds) by :func:`select`, which writes the evidence; the
benchmark's evaluation splits run after that, once.

The package, one module per stage: ``config`` (the run's settings and the names of what it
makes), ``data`` (counterfactual and on-policy data), ``training`` (the training jobs),
``rounds`` (the on-policy rounds and the Q models after them), ``selection`` (the choices on
validation) and ``pipeline`` (the run, step by step). The names below are its public ones."""

from __future__ import annotations

from mpa.evaluation.reproduce.config import (
    BASELINE_SCHEDULES,
    DAGGER_VALUE,
    FALLBACK_DRIVER,
    FALLBACK_VALUE,
    FINAL_VALUE,
    FROZEN_SETTINGS,
    MAX_ONPOLICY_ROUNDS,
    SELECTION_CANDIDATES,
    STEPS,
    ReproduceConfig,
    adapter_names,
    baseline_epochs_choices,
    baseline_schedule,
    dagger_value,
    epochs_folder,
    fallback_folder,
    frozen_difference,
    has_final_values,
    onpolicy_folder,
    quick_config,
    run_models,
    value_names,
)
from mpa.evaluation.reproduce.pipeline import benchmark_config, reproduce
from mpa.evaluation.reproduce.rounds import onpolicy_driver
from mpa.evaluation.reproduce.selection import (
    SELECTION_METRIC,
    candidates,
    paper_choice,
    select,
    select_baselines,
    selection_markdown,
)
from mpa.evaluation.reproduce.training import TrainJob, run_train_job, train_jobs

__all__ = [
    "BASELINE_SCHEDULES",
    "DAGGER_VALUE",
    "FALLBACK_DRIVER",
    "FALLBACK_VALUE",
    "FINAL_VALUE",
    "FROZEN_SETTINGS",
    "MAX_ONPOLICY_ROUNDS",
    "SELECTION_CANDIDATES",
    "SELECTION_METRIC",
    "STEPS",
    "ReproduceConfig",
    "TrainJob",
    "adapter_names",
    "baseline_epochs_choices",
    "baseline_schedule",
    "benchmark_config",
    "candidates",
    "dagger_value",
    "epochs_folder",
    "fallback_folder",
    "frozen_difference",
    "has_final_values",
    "onpolicy_driver",
    "onpolicy_folder",
    "paper_choice",
    "quick_config",
    "reproduce",
    "run_models",
    "run_train_job",
    "select",
    "select_baselines",
    "selection_markdown",
    "train_jobs",
    "value_names",
]

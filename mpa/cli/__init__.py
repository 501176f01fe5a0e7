"""The ``mpa`` command line: the whole command tree, in the order ``mpa --help`` lists it.

Each group's commands live in one module: ``data`` (counterfactual data, expert datasets),
``train``, ``sim`` (episodes, the HUGSIM bridge, the viewer, records, scoring), ``scenes`` and
``evaluation`` (eval, benchmark, reproduce, study); ``app`` is the root group, ``common`` what
they share."""

from __future__ import annotations

import typer

from mpa.cli import data, evaluation, scenes, sim, train
from mpa.cli.app import app


def _group(name: str, help: str) -> typer.Typer:
    sub = typer.Typer(no_args_is_help=True, help=help)
    app.add_typer(sub, name=name)
    return sub


sim_app = _group("sim", "Closed-loop simulation.")
scenes_app = _group("scenes", "Benchmark scenes.")
agent_app = _group("agent", "Agents and the HUGSIM bridge.")
cf_app = _group("counterfactual", "Counterfactual data (the paper's Algorithm 1).")
dataset_app = _group("dataset", "Expert datasets (zarr).")
train_app = _group("train", "Training.")

cf_app.command("generate")(data.counterfactual_generate)
cf_app.command("stats")(data.counterfactual_stats)
dataset_app.command("build")(data.dataset_build)
train_app.command("adapter")(train.train_adapter_cmd)
train_app.command("value")(train.train_value_cmd)
train_app.command("baseline")(train.train_baseline_cmd)
train_app.command("perception")(train.train_perception_cmd)
train_app.command("base")(train.train_base)
agent_app.command("serve-hugsim")(sim.agent_serve_hugsim)
sim_app.command("run")(sim.sim_run)
app.command("viz")(sim.viz)
app.command("record")(sim.record_export)
app.command("score")(sim.score)
scenes_app.command("list")(scenes.scenes_list)
scenes_app.command("build")(scenes.scenes_build)
scenes_app.command("import-commonroad")(scenes.scenes_import_commonroad)
scenes_app.command("figures")(scenes.scenes_figures)
scenes_app.command("build-demo")(scenes.scenes_build_demo)
app.command("eval")(evaluation.eval_cmd)
app.command("benchmark")(evaluation.benchmark_cmd)
app.command("reproduce")(evaluation.reproduce_cmd)
app.command("study")(evaluation.study_cmd)

__all__ = ["app"]

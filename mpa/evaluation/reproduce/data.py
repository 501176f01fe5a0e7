"""The run's counterfactual data: each base's expert data on the training scenes, and the
on-policy data of an MPA agent driving them (the rounds of `mpa.evaluation.reproduce.rounds`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mpa.evaluation.reproduce.config import ReproduceConfig, adapter_names, missing_models


def scene_dirs(cfg: ReproduceConfig) -> list[Path]:
    if cfg.train_scene_dirs:
        return [Path(p) for p in cfg.train_scene_dirs]
    from mpa.evaluation.studies import train_scene_dirs

    dirs = train_scene_dirs(cfg.train_scenes)
    if cfg.train_adversarial_scenes:
        dirs += train_scene_dirs(cfg.train_adversarial_scenes, split="train_adversarial")
    return dirs


def generate_data(out: Path, cfg: ReproduceConfig, say: Callable[[str], None]) -> dict[str, Path]:
    """OUT/data/BASE for every base whose data a missing model needs (finished shards are skipped
    by the generator; with every model in place, as after ``bench.ship_models --to``, none)."""
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    missing = missing_models(out, cfg)
    shared = any(not n.startswith("adapter-") for n in missing)  # Q models, baselines: on every base
    data = {}
    for base in cfg.bases:
        folder = out / "data" / base
        data[base] = folder
        if not (shared or set(adapter_names(cfg, base)) & set(missing)):
            continue
        if not (folder / "manifest.json").is_file():
            dirs = scene_dirs(cfg)
            say(f"counterfactual data of {base} ({len(dirs)} scenes)")
            gcfg = GenerateConfig(
                base=base,
                horizon=cfg.horizon,
                beams=cfg.beams,
                frame_stride=cfg.frame_stride,
                seed=cfg.seed,
                tail=cfg.tail,
                tail_counts=cfg.tail_counts,
            )
            generate(
                dirs, folder, gcfg, workers=cfg.workers, make_agent=make_agent, progress=scene_counter(say, base, dirs)
            )
            compare_committed(out, cfg, folder, say)
    return data


def compare_committed(out: Path, cfg: ReproduceConfig, folder: Path, say: Callable[[str], None]) -> None:
    """A dataset generated again: the same as the one the committed models trained on?"""
    if cfg.benchmark.committed:
        from mpa.evaluation.run_state import check_regenerated

        check_regenerated(out, Path(cfg.benchmark.committed), folder, say)


def scene_counter(say: Callable[[str], None], what: str, dirs: list) -> Callable[[], None]:
    """A progress callback that says how many of the scenes are done."""
    done = [0]

    def tick() -> None:
        done[0] += 1
        say(f"data of {what}: {done[0]}/{len(dirs)} scenes")

    return tick


def drive_round(cfg: ReproduceConfig, agent: str, folder: Path, models: Path, say: Callable[[str], None]) -> None:
    """FOLDER: the on-policy data of ``agent`` (an MPA agent with the run's checkpoints) driving
    the run's training scenes, a state every ``onpolicy_stride`` steps, with the run's returns."""
    import functools

    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    maker = functools.partial(make_agent, models=(str(models),))  # picklable: the pool's workers build it
    dirs = scene_dirs(cfg)
    say(f"on-policy data of {agent} ({len(dirs)} scenes)")
    gcfg = GenerateConfig(
        base=agent,
        states="agent",
        horizon=cfg.horizon,
        frame_stride=cfg.onpolicy_stride,
        seed=cfg.seed,
        tail=cfg.tail,
        tail_counts=cfg.tail_counts,
    )
    generate(dirs, folder, gcfg, workers=cfg.workers, make_agent=maker, progress=scene_counter(say, agent, dirs))

"""A reproduce run's small results, kept between working sessions.

A full ``mpa reproduce`` takes longer than a working session, and its output folder does not
outlive the machine. Its data (gigabytes of rendered states) is left behind; what is kept, and
committed, is small:

    COMMITTED/run/reproduce.json     the run's configuration (later sessions go on with its settings)
    COMMITTED/run/models/NAME/       every finished checkpoint (config.json with provenance, weights)
    COMMITTED/run/data/FOLDER.json   every dataset's content fingerprint, as the models trained on it
    COMMITTED/run/models/epochs-E/NAME/  the baselines' checkpoints after E epochs (the budget and
                                     the snapshots the validation chooses among)
    COMMITTED/run/models/[epochs-E/].NAME.training.safetensors  the training state of a checkpoint
                                     still training (``mpa.training.state``): a training longer than a
                                     session goes on from its last finished epoch
    COMMITTED/run/regenerated.json   the last session's regenerated datasets against the committed ones
    COMMITTED/run/selection.json     the frozen choice, once made (baseline_selection.json: the
                                     baselines' epochs)
    COMMITTED/validation.csv         the selection's finished validation episodes
    COMMITTED/validation-baselines/NAME/epochs-E.csv  those of each baseline snapshot (the choice of
                                     its epochs)
    COMMITTED/main.csv, ablations.csv  the benchmark tables' finished episodes
    COMMITTED/run/studies/NAME/      a study's checkpoints (models/), data fingerprints (data/),
                                     the settings they were made with (settings.json) and,
                                     once it finished, its points and agents (study.json)
    COMMITTED/studies/NAME.csv       a study's finished episodes

``save_run`` writes it (``python -m bench.commit_run --run OUT``). ``mpa reproduce --committed
COMMITTED`` takes it back: the committed checkpoints go to OUT/models where it lacks them, so no
model is trained twice; only the data a missing model still needs is generated again, and each
regenerated dataset is compared with the fingerprint of the one the committed models trained on
(OUT/regenerated.json; a difference is said, and the run goes on with the new data). A
study does the same in its folder (``restore_study``): it trains only the points' missing
checkpoints, generates a point's data only for them, and runs only the episodes not committed."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

from mpa.errors import InputError
from mpa.storage.names import check_name

RUN = "run"
STUDIES = "studies"
REGENERATED = "regenerated.json"
CHECKPOINT_FILES = ("config.json", "model.safetensors")
BASELINE_SELECTION = "baseline_selection.json"
SNAPSHOTS = "epochs-*"  # OUT/models/epochs-E: checkpoints after E epochs (the baselines')
CHOICES = ("selection.json", BASELINE_SELECTION)  # a run's frozen choices
BASELINE_VALIDATION = "validation-baselines"  # OUT/validation-baselines/NAME/epochs-E: a snapshot's episodes


def finished_checkpoint(folder: Path) -> bool:
    """A checkpoint of a finished training: its config records a provenance."""
    try:
        cfg = json.loads((folder / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    prov = cfg.get("training", {}).get("provenance") if isinstance(cfg, dict) else None
    return isinstance(prov, dict) and (folder / "model.safetensors").is_file()


def _same_files(a: Path, b: Path) -> bool:
    return all((a / f).read_bytes() == (b / f).read_bytes() for f in CHECKPOINT_FILES)


def copy_checkpoint(src: Path, dst: Path) -> None:
    """The checkpoint files of ``src`` into the new folder ``dst``, in one rename (a reader
    never sees half a model)."""
    tmp = dst.with_name(f".{dst.name}.copying")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for f in CHECKPOINT_FILES:
        shutil.copy2(src / f, tmp / f)
    tmp.rename(dst)


def _models(folder: Path) -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith(".") and finished_checkpoint(p))


def save_run(
    out: Path, committed: Path, difference: Callable[[dict, dict], str], say: Callable[[str], None] = print
) -> dict:
    """OUT's small results into COMMITTED (see the module's docstring); returns what was written.
    ``difference(committed_cfg, run_cfg)``: the frozen setting in which two runs' reproduce.json
    differ, "" if none (``mpa.evaluation.reproduce.frozen_difference``): a committed run of
    other settings is refused. A committed checkpoint is never replaced: one of the same name
    with other weights means another run (refused). A dataset's fingerprint stays the first one
    committed (the data the earlier models trained on); a regeneration's other one is said."""
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    out, committed = Path(out), Path(committed)
    if not (out / "reproduce.json").is_file():
        raise InputError(f"{out}: no reproduce.json; expected an `mpa reproduce --out` folder")
    run = committed / RUN
    if (run / "reproduce.json").is_file():
        problem = difference(
            read_json(run / "reproduce.json", "committed reproduce configuration", kind=dict),
            read_json(out / "reproduce.json", "reproduce configuration", kind=dict),
        )
        if problem:
            raise InputError(f"{run / 'reproduce.json'}: the committed run differs from {out}: {problem}")
    written: dict = {
        "models": _save_checkpoints(out / "models", run / "models"),
        "snapshots": {d.name: _save_checkpoints(d, run / "models" / d.name) for d in _snapshot_folders(out / "models")},
        "data": _save_fingerprints(out / "data", run / "data", say),
        "training_states": _save_states(out / "models", run / "models"),
    }
    for d in _snapshot_folders(out / "models"):
        written["training_states"] += [f"{d.name}/{n}" for n in _save_states(d, run / "models" / d.name)]
    for name in ("reproduce.json", *CHOICES, REGENERATED):  # regenerated.json: the data this machine made
        if (out / name).is_file():
            write_text(run / name, (out / name).read_text())
    written["selection"] = (out / "selection.json").is_file()
    written["validation"] = _save_episodes(out / "validation", committed / "validation.csv")
    # the baselines' snapshots on validation (their choice of epochs goes on where it stopped)
    written["baseline_validation"] = {}
    for folder in sorted((out / BASELINE_VALIDATION).glob(f"*/{SNAPSHOTS}")):
        name, epochs = folder.parent.name, folder.name
        check_name(name, "baseline name", out / BASELINE_VALIDATION)
        check_name(epochs, "snapshot folder", folder.parent)
        rows = _save_episodes(folder, committed_baseline_episodes(committed, name, epochs))
        written["baseline_validation"][f"{name}/{epochs}"] = rows
    # the benchmark as far as it ran (`mpa reproduce --committed` runs only the rest): each
    # table's episodes, and each study's checkpoints, data fingerprints, settings and episodes
    bench = out / "benchmark"
    parts = sorted(p.parent.name for p in bench.glob("*/episodes") if p.parent.name != STUDIES)
    written["episodes"] = {part: _save_episodes(bench / part, committed / f"{part}.csv") for part in parts}
    written["studies"] = {}
    for root in sorted(p for p in (bench / STUDIES).glob("*") if (p / "settings.json").is_file()):
        check_name(root.name, "study name", bench / STUDIES)
        models, csv = study_committed(committed, root.name)
        for name in ("settings.json", "study.json"):  # study.json: what rebuilds its figure from csv
            if (root / name).is_file():
                write_text(models.parent / name, (root / name).read_text())
        written["studies"][root.name] = {
            "models": _save_checkpoints(root / "models", models),
            "data": _save_fingerprints(root / "data", models.parent / "data", say),
            "episodes": _save_episodes(root / "eval", csv),
        }
    return written


def committed_baseline_episodes(committed: Path, name: str, epochs: str) -> Path:
    """COMMITTED/validation-baselines/NAME/epochs-E.csv: the validation episodes of a baseline's
    snapshot (one file per snapshot: the rows of one agent name, each with its own checkpoints)."""
    folder = Path(committed) / BASELINE_VALIDATION / check_name(name, "baseline name")
    return folder / f"{check_name(epochs, 'snapshot')}.csv"


def _snapshot_folders(models: Path) -> list[Path]:
    """The epochs-E folders of a models folder (names checked: they become paths)."""
    folders = sorted(p for p in Path(models).glob(SNAPSHOTS) if p.is_dir())
    for p in folders:
        check_name(p.name, "snapshot folder", models)
    return folders


def study_committed(committed: Path, study: str) -> tuple[Path, Path]:
    """Where a run's study ``study`` is committed: its checkpoints (COMMITTED/run/studies/NAME/
    models, beside its settings.json and data fingerprints) and its episodes
    (COMMITTED/studies/NAME.csv)."""
    check_name(study, "study name", committed)
    return Path(committed) / RUN / STUDIES / study / "models", Path(committed) / STUDIES / f"{study}.csv"


def _save_checkpoints(src: Path, dst: Path) -> list[str]:
    """Every finished checkpoint of ``src`` that ``dst`` lacks, copied there; returns their names.
    One of the same name with other weights is refused (another run)."""
    copied = []
    for name in _models(src):
        check_name(name, "checkpoint name", src)
        if (dst / name).exists():
            if not _same_files(src / name, dst / name):
                raise InputError(
                    f"{dst / name}: a committed checkpoint of this name holds other weights than {src / name}; "
                    "the committed run is another one (commit into another folder)"
                )
            continue
        dst.mkdir(parents=True, exist_ok=True)
        copy_checkpoint(src / name, dst / name)
        copied.append(name)
    return copied


STATE_SUFFIX = ".training.safetensors"  # mpa.training.state.state_file: .NAME.training.safetensors


def _states(folder: Path) -> dict[str, Path]:
    """checkpoint name -> its training state file in ``folder`` (names checked: they become paths)."""
    found = {}
    for p in sorted(Path(folder).glob(f".*{STATE_SUFFIX}")) if Path(folder).is_dir() else []:
        name = p.name[1 : -len(STATE_SUFFIX)]
        check_name(name, "checkpoint name of a training state", folder)
        found[name] = p
    return found


def _save_states(src: Path, dst: Path) -> list[str]:
    """The training state of every checkpoint still training in ``src`` into ``dst`` (replacing
    the one an earlier commit wrote there: this one is further on); a committed state whose
    checkpoint is committed now is removed (it has served). Returns the names copied."""
    from mpa.storage.atomic import write_bytes

    copied = []
    for name, state in _states(src).items():
        if finished_checkpoint(src / name):
            continue  # finished after the last epoch's state was written
        target = dst / state.name
        data = state.read_bytes()
        if not target.is_file() or target.read_bytes() != data:
            dst.mkdir(parents=True, exist_ok=True)
            write_bytes(target, data)
            copied.append(name)
    for name, state in _states(dst).items():
        if finished_checkpoint(dst / name):
            state.unlink()
    return copied


def _restore_states(src: Path, dst: Path, say: Callable[[str], None]) -> list[str]:
    """The committed training state of every checkpoint that ``dst`` has neither finished nor
    begun (no state of its own), copied there: its training goes on from that epoch."""
    from mpa.storage.atomic import write_bytes

    copied = []
    for name, state in _states(src).items():
        if finished_checkpoint(dst / name) or (dst / state.name).is_file():
            continue
        dst.mkdir(parents=True, exist_ok=True)
        write_bytes(dst / state.name, state.read_bytes())
        copied.append(name)
    if copied:
        say(f"from {src}: the training states of {', '.join(copied)} (trained for part of their epochs)")
    return copied


def _save_fingerprints(src: Path, dst: Path, say: Callable[[str], None]) -> list[str]:
    """DST/FOLDER.json: the content fingerprint of every finished dataset SRC/FOLDER that DST
    lacks (the first one stays: the data earlier models trained on); returns the folders."""
    from mpa.counterfactual.shards import content_fingerprint
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    written = []
    for manifest in sorted(src.glob("*/manifest.json")):
        folder = manifest.parent.name
        check_name(folder, "dataset folder", src)
        fp = content_fingerprint(manifest.parent)
        ref = dst / f"{folder}.json"
        if ref.is_file():
            old = read_json(ref, "committed data fingerprint", kind=dict)
            if old.get("content_sha256") != fp["content_sha256"]:
                say(f"note: {folder} differs from its committed fingerprint (kept: the data earlier models trained on)")
            continue
        write_text(ref, json.dumps(fp, indent=1))
        written.append(folder)
    return written


def _save_episodes(folder: Path, dst: Path) -> int:
    """DST (a committed episodes CSV): the finished episodes of the eval folder ``folder``, with
    the committed rows of the same checkpoints it lacks; returns the rows written."""
    from mpa.evaluation.committed import finished_rows, merge_committed

    return merge_committed(finished_rows(folder), dst)


def restore_checkpoints(src: Path, dst: Path, names: list[str] | None, say: Callable[[str], None]) -> list[str]:
    """The finished checkpoints of SRC (those among ``names``; None: all) that DST lacks, copied
    there; returns their names."""
    copied = []
    for name in _models(src) if names is None else names:
        check_name(name, "checkpoint name", src)
        if (dst / name / "config.json").is_file() or not finished_checkpoint(src / name):
            continue
        dst.mkdir(parents=True, exist_ok=True)
        copy_checkpoint(src / name, dst / name)
        copied.append(name)
    if copied:
        say(f"from {src}: {', '.join(copied)} (trained in an earlier session)")
    return copied


def restore_run(out: Path, committed: Path, names: list[str], say: Callable[[str], None]) -> list[str]:
    """The committed checkpoints among ``names`` that OUT/models lacks, copied there, and a
    committed selection OUT lacks; returns the names copied. The caller has checked that the
    committed run has this run's frozen settings."""
    from mpa.storage.atomic import write_text

    run = Path(committed) / RUN
    copied = restore_checkpoints(run / "models", Path(out) / "models", names, say)
    _restore_states(run / "models", Path(out) / "models", say)
    for folder in _snapshot_folders(run / "models"):
        got = restore_checkpoints(folder, Path(out) / "models" / folder.name, None, say)
        copied += [f"{folder.name}/{n}" for n in got]
        _restore_states(folder, Path(out) / "models" / folder.name, say)
    for name in CHOICES:
        if (run / name).is_file() and not (Path(out) / name).is_file():
            write_text(Path(out) / name, (run / name).read_text())
            say(f"from {run}: the frozen {name}")
    return copied


def restore_study(root: Path, committed: Path, study: str, say: Callable[[str], None]) -> Path | None:
    """A study's committed state into its folder ROOT: the settings its checkpoints were made
    with (where ROOT has none yet, so that ``check_study_settings`` refuses other ones) and
    the checkpoints ROOT/models lacks. Returns the committed episodes CSV, if there is one."""
    from mpa.storage.atomic import write_text

    models, csv = study_committed(committed, study)
    settings = models.parent / "settings.json"
    if settings.is_file() and not (Path(root) / "settings.json").is_file():
        write_text(Path(root) / "settings.json", settings.read_text())
    restore_checkpoints(models, Path(root) / "models", None, say)
    return csv if csv.is_file() else None


def check_regenerated(
    out: Path, committed: Path, folder: Path, say: Callable[[str], None], fingerprints: Path | None = None
) -> bool | None:
    """Compare the dataset ``folder`` (OUT/data/FOLDER) with the committed fingerprint of the
    one the committed models trained on (in ``fingerprints``, default COMMITTED/run/data):
    True (the same data), False (different: said and recorded in OUT/regenerated.json), None
    (nothing committed to compare with)."""
    from mpa.counterfactual.shards import content_fingerprint
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    ref = Path(fingerprints or Path(committed) / RUN / "data") / f"{Path(folder).name}.json"
    if not ref.is_file():
        return None
    committed_fp = read_json(ref, "committed data fingerprint", kind=dict)
    want = committed_fp.get("content_sha256")
    fp = content_fingerprint(folder)
    got = fp["content_sha256"]
    path = Path(out) / REGENERATED
    record = read_json(path, "regeneration record", kind=dict) if path.is_file() else {}
    entry = {"committed": want, "regenerated": got, "same": want == got}
    old_shards = committed_fp.get("shards_sha256")
    if isinstance(old_shards, dict):  # committed by a version that records each scene's digest
        new_shards = fp["shards_sha256"]
        scenes = {*old_shards, *new_shards}
        entry["differing_scenes"] = sorted(s for s in scenes if old_shards.get(s) != new_shards.get(s))
    record[Path(folder).name] = entry
    write_text(path, json.dumps(record, indent=1, sort_keys=True))
    if want != got:
        where = entry.get("differing_scenes")
        more = ", ..." if where and len(where) > 5 else ""
        scenes = f" in {len(where)} scene(s) ({', '.join(where[:5])}{more})" if where else ""
        say(
            f"warning: {folder} generated again differs from the data the committed models trained on "
            f"({ref}){scenes}; the models trained from now on use the new data ({path})"
        )
    return want == got

"""The README's test command is the one CI runs; the bundled manifest is well formed."""

import re

from mpa.scene.catalog import list_scenes
from mpa.scene.io import load_scene
from tests.conftest import REPO


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    assert len(blocks) >= 2
    test_cmd = blocks[1].strip()
    assert "pytest" in test_cmd
    ci = (REPO / ".ci" / "run").read_text()
    # CI creates the venv itself, then runs the README's command after its venv step
    tail = test_cmd.split("&& ", 2)[2]
    assert tail in ci


def test_manifest_lists_demo_scenes_and_the_suite_splits():
    entries = list_scenes()
    splits = {e["split"] for e in entries}
    assert {"demo", "train", "in_domain", "unseen", "safety_critical"} <= splits
    assert all(set(e) == {"id", "split", "path", "built"} for e in entries)
    for e in entries:
        if e["split"] == "demo":  # committed; the suite is built by `mpa scenes build`
            assert load_scene(e["path"]).id == e["id"]
    train = {e["id"] for e in entries if e["split"] == "train"}
    assert {e["id"] for e in entries if e["split"] == "in_domain"} <= train
    assert all(e["id"].startswith("A_") for e in entries if e["split"] == "train")
    assert all(e["id"].startswith("B_") for e in entries if e["split"] == "unseen")


def test_every_command_takes_seed():
    """The project's rule: every `mpa` command takes --seed (walks the whole command tree)."""
    import typer

    import mpa.cli  # noqa: F401  (registers every command on the root group)
    from mpa.cli.app import app

    def leaves(command, path):
        subs = getattr(command, "commands", None)
        if not subs:
            yield " ".join(path), {o for p in command.params for o in getattr(p, "opts", [])}
            return
        for name, sub in subs.items():
            yield from leaves(sub, [*path, name])

    commands = dict(leaves(typer.main.get_command(app), ["mpa"]))
    assert len(commands) >= 20 and "mpa eval" in commands and "mpa train adapter" in commands
    assert [name for name, opts in commands.items() if "--seed" not in opts] == []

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

"""The README's test command is the one CI runs; the bundled manifest lists real scenes."""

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


def test_bundled_scenes_load():
    entries = list_scenes()
    assert {e["id"] for e in entries} >= {"straight_lead", "intersection_left"}
    for e in entries:
        assert load_scene(e["path"]).id == e["id"]

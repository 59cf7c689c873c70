"""The nuPlan pin list is one file: the Dockerfile and docs/nuplan.md install it, and name its commits."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PINS = ROOT / "requirements" / "nuplan.txt"


def _pins() -> dict:
    lines = [line.split("#")[0].strip() for line in PINS.read_text().splitlines()]
    pins = dict(line.split("==", 1) for line in lines if line)
    return {name.lower().replace("_", "-"): version for name, version in pins.items()}


def _commits(text: str) -> dict:
    return dict(re.findall(r"(nuplan-devkit|tuplan_garage)\s+https://github\.com/\S+\s+([0-9a-f]{40})", text))


def test_every_pin_is_exact_and_the_list_holds_what_the_devkit_needs():
    pins = _pins()
    for line in PINS.read_text().splitlines():
        body = line.split("#")[0].strip()
        assert not body or re.fullmatch(r"[A-Za-z0-9_.-]+==[0-9][A-Za-z0-9.]*", body), f"not an exact pin: {line!r}"
    # the devkit's feature cache imports joblib; nuBoard needs these two
    assert {"joblib", "nest-asyncio", "selenium", "numpy", "sqlalchemy", "protobuf", "ray"} <= set(pins)
    assert pins["numpy"].startswith("1.") and pins["sqlalchemy"].startswith("1.4") and pins["protobuf"].startswith("3.20")


def test_the_dockerfile_installs_the_pin_list_and_pins_nothing_of_its_own():
    docker = (ROOT / "Dockerfile").read_text()
    assert "COPY requirements/nuplan.txt requirements/nuplan.txt" in docker and "pip install -r requirements/nuplan.txt" in docker
    own = set(re.findall(r'"([A-Za-z0-9_.-]+)==', docker)) - {"torch"}
    assert not own, f"the Dockerfile pins {sorted(own)} itself; pins belong in requirements/nuplan.txt"
    assert "PYTHONPATH" not in re.sub(r"#.*", "", docker), "the editable install needs no PYTHONPATH"
    devkit = re.search(r"ARG NUPLAN_DEVKIT_COMMIT=([0-9a-f]{40})", docker).group(1)
    assert devkit == _commits(PINS.read_text())["nuplan-devkit"]


def test_the_install_guide_installs_the_pin_list_at_the_pinned_devkit_commit():
    guide = (ROOT / "docs" / "nuplan.md").read_text()
    assert "pip install -r betop-planner/requirements/nuplan.txt" in guide
    commits = _commits(PINS.read_text())
    assert set(commits) == {"nuplan-devkit", "tuplan_garage"}
    assert f"checkout --detach {commits['nuplan-devkit']}" in guide
    # no second, drifting list of versions in the guide's shell blocks
    blocks = "\n".join(re.findall(r"```bash\n(.*?)```", guide, flags=re.S))
    stray = [v for v in re.findall(r"\b([A-Za-z0-9_-]+)==", blocks) if v != "torch"]
    assert not stray, f"docs/nuplan.md pins {stray} outside requirements/nuplan.txt"

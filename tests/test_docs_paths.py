"""``docs/ARCHITECTURE.md`` names only files and folders that exist.

The rule, kept simple on purpose:

- **Which tokens.** Every backticked span outside fenced code blocks that is one path: no
  spaces, only letters, digits, ``_ . / -``, and either ending in ``.py``, ``.yaml`` or ``.md``
  or ending in ``/`` (a folder). ``path:name`` keeps the path before the colon. Spans with a
  placeholder (``<output_dir>/closed_loop/``) or braces hold no one path and are not checked;
  nor are dotted names (``betop_inference.cap_speed``) or other extensions (``best.pt``).
- **Where a token is looked up.** A paragraph (a list item with its indented continuation lines,
  a table row, or a plain paragraph) is *about a package* when it is a list item that starts with
  a backticked folder of ``betop_planner/`` (``- `planners/` — ...``). A token with a slash
  resolves against the repository root, ``betop_planner/`` or that package; a bare file name
  against the repository root or ``betop_planner/``, or anywhere below the paragraph's package
  (``motion_models.py`` in the ``planners/`` item is ``planners/pdm/motion_models.py``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator, List, Optional, Tuple

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = REPO_ROOT / "betop_planner"
ARCHITECTURE = REPO_ROOT / "docs" / "ARCHITECTURE.md"
PATH_TOKEN = re.compile(r"^[A-Za-z0-9_./-]+(\.py|\.yaml|\.md|/)$")
SPAN = re.compile(r"`([^`\n]+)`")
PACKAGE_ITEM = re.compile(r"^- `([A-Za-z0-9_]+)/`")


def paragraphs(text: str) -> Iterator[str]:
    """Split markdown into paragraphs: list items (with their indented continuation lines), table
    rows and plain paragraphs; fenced code blocks (diagrams) are left out.

    :param text: the markdown.
    :return: each paragraph's text.
    """
    current: List[str] = []
    fenced = False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            if current:
                yield "\n".join(current)
            current = []
            continue
        if fenced:
            continue
        starts_new = not line.strip() or line.startswith(("- ", "#", "|"))
        if starts_new and current:
            yield "\n".join(current)
            current = []
        if line.strip():
            current.append(line)
    if current:
        yield "\n".join(current)


def paragraph_package(paragraph: str) -> Optional[Path]:
    """:param paragraph: one paragraph.
    :return: the ``betop_planner/`` folder the paragraph is about, None when it is about none."""
    match = PACKAGE_ITEM.match(paragraph)
    if match is None or not (PACKAGE / match.group(1)).is_dir():
        return None
    return PACKAGE / match.group(1)


def path_tokens(paragraph: str) -> List[str]:
    """:param paragraph: one paragraph. :return: its backticked path tokens (see the module docstring)."""
    tokens = []
    for span in SPAN.findall(paragraph):
        token = span.split(":", 1)[0]
        if PATH_TOKEN.match(token):
            tokens.append(token)
    return tokens


def resolves(token: str, package: Optional[Path]) -> bool:
    """:param token: a path token. :param package: the paragraph's package folder, or None.
    :return: whether the token names a file or folder that exists."""
    roots = [REPO_ROOT, PACKAGE] + ([package] if package is not None else [])
    if any((root / token).exists() for root in roots):
        return True
    # a bare file name may sit anywhere below the package the paragraph is about
    return "/" not in token.rstrip("/") and package is not None and any(package.rglob(token.rstrip("/")))


def missing_paths(text: str) -> List[Tuple[str, str]]:
    """:param text: markdown. :return: (token, the paragraph's first line) of every token that resolves nowhere."""
    missing = []
    for paragraph in paragraphs(text):
        package = paragraph_package(paragraph)
        for token in path_tokens(paragraph):
            if not resolves(token, package):
                missing.append((token, paragraph.splitlines()[0][:80]))
    return missing


def test_architecture_names_only_paths_that_exist() -> None:
    missing = missing_paths(ARCHITECTURE.read_text(encoding="utf-8"))
    assert not missing, "docs/ARCHITECTURE.md names paths that do not exist: " + "; ".join(f"`{token}` (in: {where})" for token, where in missing)


def test_the_check_reads_enough_of_the_file() -> None:
    """A rule that matched nothing would pass on any text: the file's paths are really read."""
    tokens = [t for p in paragraphs(ARCHITECTURE.read_text(encoding="utf-8")) for t in path_tokens(p)]
    assert len(tokens) > 80 and "planners/interface.py" in tokens and "checkpoints/" in tokens


def test_a_missing_module_is_caught_bare_or_with_its_folder() -> None:
    text = (
        "- `planners/` — PDM-Closed in `pdm/` (`motion_models.py`, `observation.py`, `scorer.py`).\n"
        "  More of the same item: `planners/pdm/scorer.py`, `pdm/scorer.py`, `metrics/pdm_scorer.py`.\n"
        "\n"
        "| `scene.py` | `nowhere/scene.py` |\n"
        "- `models/` is no package, so `costs.py` here is looked up at the top only.\n"
    )
    assert sorted(token for token, _ in missing_paths(text)) == sorted(
        ["scorer.py", "planners/pdm/scorer.py", "pdm/scorer.py", "nowhere/scene.py", "models/", "costs.py"]
    )


def test_placeholders_dotted_names_and_other_files_are_not_paths() -> None:
    assert path_tokens(
        "`<output_dir>/closed_loop/` `config/nuplan/{a,b}` `betop_inference.cap_speed` `best.pt` "
        "`betop simulate` `training/cache.py:cache_config_hash`"
    ) == ["training/cache.py"]

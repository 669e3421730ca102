"""The Sphinx docs build without warnings, and their runnable code is covered by examples/.

Building needs the ``docs`` extra (``pip install -e .[docs]``): when Sphinx or MyST is missing,
``test_docs_build_without_warnings`` fails rather than skips. The build is marked ``slow``
(``pytest -m slow tests/test_docs.py``); the check that every page's Python code names its
example script is fast.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
EXAMPLES = ROOT / "examples"
PYTHON_BLOCK = re.compile(r"^(```python|\.\. code-block:: python)", re.MULTILINE)
EXAMPLE_NAME = re.compile(r"examples/(\w+\.py)")


def doc_pages() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*") if p.suffix in (".md", ".rst") and "_build" not in p.parts)


@pytest.mark.slow  # the build takes about 13 s of CPU (20+ s wall under load) on the 2-core development machine
def test_docs_build_without_warnings(tmp_path):
    missing = [name for name in ("sphinx", "myst_parser") if importlib.util.find_spec(name) is None]
    if missing:
        pytest.fail(f"{missing} not installed: the docs test needs the docs extra. Fix: pip install -e .[docs]")
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS), str(tmp_path / "html")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, f"sphinx-build -W failed:\n{result.stdout}\n{result.stderr}"
    assert (tmp_path / "html" / "index.html").is_file()
    assert (tmp_path / "html" / "modules" / "qmix.html").is_file()


@pytest.mark.parametrize("page", [p.relative_to(DOCS).as_posix() for p in doc_pages()])
def test_python_code_names_the_example_that_runs_it(page):
    text = (DOCS / page).read_text()
    if not PYTHON_BLOCK.search(text):
        return
    named = set(EXAMPLE_NAME.findall(text))
    assert named, f"docs/{page} has Python code but names no examples/*.py script that runs it"
    for name in named:
        assert (EXAMPLES / name).is_file(), f"docs/{page} names examples/{name}, which does not exist"

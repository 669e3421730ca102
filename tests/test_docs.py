"""The Sphinx docs build without warnings, their Python code runs, and it is covered by examples/.

Building needs the ``docs`` extra (``pip install -e .[docs]``): when Sphinx or MyST is missing,
``test_docs_build_without_warnings`` fails rather than skips. The build is marked ``slow``
(``pytest -m slow tests/test_docs.py``); the check that every page's Python code names its
example script is fast.

:func:`test_page_python_code_runs` runs each page's Python blocks (and the README's), in order,
as one script in a fresh interpreter, with the training budgets cut to a few hundred steps
(:data:`SHRINK`): it catches a renamed argument or a broken import in the docs, not the figures.
Pages whose code needs an LLM's weights (:data:`NOT_RUN`) are left to their example scripts.
"""

from __future__ import annotations

import importlib.util
import os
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


#: pages whose Python code is not run here, and why
NOT_RUN = {
    "guide/llm.md": "downloads and runs an LLM (examples/llm_planner.py covers it)",
    "guide/finetune.md": "fine-tunes an LLM (examples/finetune_planner.py covers it)",
}
#: (pattern, replacement): budgets a docs snippet states, cut so that the page runs in seconds
SHRINK = [
    (re.compile(r"\blearn\((total_timesteps=)?\d[\d_]*"), r"learn(\g<1>300"),
    (re.compile(r"\blearning_starts=\d[\d_]*"), "learning_starts=100"),
    (re.compile(r"\bn_eval_episodes=\d[\d_]*"), "n_eval_episodes=1"),
]
RST_BLOCK = re.compile(r"^\.\. code-block:: python\n\n((?:[ \t]+.*\n|\n)+)", re.MULTILINE)
MD_BLOCK = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


def python_blocks(path: Path) -> list[str]:
    """:return: the Python code blocks of a Markdown or reST page, in order."""
    import textwrap

    text = path.read_text()
    if path.suffix == ".rst":
        return [textwrap.dedent(block) for block in RST_BLOCK.findall(text)]
    return MD_BLOCK.findall(text)


def runnable_script(blocks: list[str]) -> str:
    """:return: the blocks as one script, budgets shrunk (one torch thread: the machine may be busy)."""
    code = "\n".join(blocks)
    for pattern, replacement in SHRINK:
        code = pattern.sub(replacement, code)
    return "import torch\ntorch.set_num_threads(1)\n" + code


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


def test_shrinking_keeps_the_code_and_cuts_the_budgets():
    script = runnable_script(["model = QMIX('MlpPolicy', env, learning_starts=1_000)\nmodel.learn(total_timesteps=200_000)"])
    assert "learning_starts=100)" in script and "model.learn(total_timesteps=300)" in script
    assert runnable_script(["model.learn(5_000_000)  # comment"]).endswith("model.learn(300)  # comment")
    rst = "Text\n\n.. code-block:: python\n\n  a = 1\n\n  b = a\n\nMore text\n"
    (Path(__file__).parent / "_rst_probe.rst").write_text(rst)
    try:
        assert python_blocks(Path(__file__).parent / "_rst_probe.rst") == ["a = 1\n\nb = a\n\n"]
    finally:
        (Path(__file__).parent / "_rst_probe.rst").unlink()


RUN_PAGES = [
    *(p.relative_to(DOCS).as_posix() for p in doc_pages() if python_blocks(p)),
    "../README.md",
]
#: runs each script given on its command line in a fresh namespace and its own folder; prints one JSON line
RUNNER = """
import json, os, sys, traceback
results = {}
for index, path in enumerate(sys.argv[1:]):
    folder = os.path.join(os.path.dirname(path), f"run_{index}")
    os.makedirs(folder)
    os.chdir(folder)
    try:
        exec(compile(open(path).read(), path, "exec"), {"__name__": "__main__"})
        results[path] = None
    except BaseException:
        results[path] = traceback.format_exc()[-3000:]
print("RESULTS " + json.dumps(results))
"""


@pytest.fixture(scope="module")
def page_runs(tmp_path_factory) -> dict[str, str | None]:
    """Run every page's script in one interpreter (imports once: ~10 s of a page's 11 are torch and SB3).

    :return: for each page, ``None`` when its code ran, else the traceback.
    """
    import json

    folder = tmp_path_factory.mktemp("pages")
    scripts = {}
    for index, page in enumerate(RUN_PAGES):
        if page in NOT_RUN:
            continue
        text = (DOCS / page).read_text()
        if any(f"{extra}:" in text and importlib.util.find_spec(extra) is None for extra in ("rware", "lbforaging")):
            continue  # skipped by the test, which says why
        script = folder / f"page_{index}.py"
        script.write_text(runnable_script(python_blocks(DOCS / page)))
        scripts[str(script)] = page
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(
        [sys.executable, "-c", RUNNER, *scripts], cwd=folder, capture_output=True, text=True, timeout=900, env=env
    )
    line = next((line for line in result.stdout.splitlines() if line.startswith("RESULTS ")), None)
    assert line is not None, f"the docs' code did not finish:\n{result.stderr[-3000:]}"
    return {scripts[path]: error for path, error in json.loads(line[len("RESULTS ") :]).items()}


@pytest.mark.parametrize("page", RUN_PAGES)
def test_page_python_code_runs(page, page_runs):
    if page in NOT_RUN:
        pytest.skip(f"docs/{page}: {NOT_RUN[page]}")
    if page not in page_runs:
        pytest.skip(f"docs/{page} uses rware or lbforaging, which is not installed")
    assert page_runs[page] is None, f"docs/{page}'s Python code fails:\n{page_runs[page]}"

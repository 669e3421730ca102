"""Sphinx configuration for sb3_qmix (built with ``sphinx-build -W -b html docs docs/_build/html``)."""

from __future__ import annotations

import importlib.util
import os
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)

with open(os.path.join(ROOT, "sb3_qmix", "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

project = "sb3_qmix"
author = "sb3_qmix contributors"
copyright = "2025, sb3_qmix contributors"
version = release = __version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "myst_parser",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
master_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "README.md"]
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

# Docstrings are reST with :param: fields (no napoleon). Signatures keep the source's hints.
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autoclass_content = "class"
# Optional dependencies of the LLM planner and fine-tuning: mocked when not installed so the
# API pages build without them.
autodoc_mock_imports = [
    name
    for name in ("transformers", "peft", "accelerate", "gguf", "openai", "datasets")
    if importlib.util.find_spec(name) is None
]

# No network during builds: intersphinx stays off, links to SB3 / PettingZoo are plain URLs.
intersphinx_mapping: dict = {}

pygments_style = "sphinx"

if importlib.util.find_spec("sphinx_rtd_theme") is not None:
    html_theme = "sphinx_rtd_theme"
    html_theme_options = {"navigation_depth": 3}
else:  # pragma: no cover - fallback when the docs extra is not installed
    html_theme = "alabaster"
html_static_path: list[str] = []
html_title = f"sb3_qmix {__version__}"


# An inline literal cannot end in a space in reST (``agent i: `` is a docutils warning, an error
# under -W). Docstrings that quote such text (the planners' answer cue) render it without the
# trailing space; the source docstrings are unchanged.
_LITERAL_WITH_TRAILING_SPACE = re.compile(r"(?:^|(?<=[\s(]))``([^`\s][^`]*?)\s+``(?=[\s).,;:]|$)")


def _strip_literal_trailing_space(app, what, name, obj, options, lines) -> None:  # noqa: ANN001
    lines[:] = [_LITERAL_WITH_TRAILING_SPACE.sub(r"``\1``", line) for line in lines]


def setup(app) -> None:  # noqa: ANN001
    app.connect("autodoc-process-docstring", _strip_literal_trailing_space)

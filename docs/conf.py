"""Sphinx configuration of jshear's documentation (`pip install -e ".[docs]"`, then
`sphinx-build -W -b html docs docs/_build/html`)."""

import os
import shutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

import jshear  # noqa: E402

project = "jshear"
author = "the jshear developers"
release = version = jshear.__version__
copyright = "2026, the jshear developers"

extensions = [
    "myst_nb",  # Markdown pages (MyST) and the stored notebooks, with their outputs
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",  # Google-style docstrings
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb"}
exclude_patterns = ["_build", "**.ipynb_checkpoints"]
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3
nb_execution_mode = "off"  # the notebooks are shown as stored, not run at build time
nb_output_stderr = "remove"  # progress bars (tqdm) and warnings of the runs
html_theme = "furo"
html_title = f"jshear {release}"
default_role = "py:obj"  # `name` in a docstring: a link where it resolves, code otherwise
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "undoc-members": False}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True
# myst.header: the pages moved from the README keep their heading levels; ref.python:
# a name such as `density` is a field of more than one config class (the first wins).
suppress_warnings = ["myst.header", "ref.python"]

# The tutorials are the repository's stored notebooks, copied in at each build.
NOTEBOOKS = {"meso.ipynb": "notebooks/meso.ipynb", "dem.ipynb": "notebooks/dem.ipynb",
             "mu_of_i.ipynb": "notebooks/mu_of_i.ipynb", "paper.ipynb": "notebooks/paper.ipynb",
             "paper_scale.ipynb": "studies/paper_scale.ipynb",
             "open_questions.ipynb": "studies/open_questions.ipynb"}
os.makedirs(os.path.join(HERE, "tutorials"), exist_ok=True)
for name, source in NOTEBOOKS.items():
    shutil.copyfile(os.path.join(ROOT, source), os.path.join(HERE, "tutorials", name))
# The figures benchmarks/RESULTS.md shows, beside the page that includes it.
for name in os.listdir(os.path.join(ROOT, "benchmarks")):
    if name.endswith(".png"):
        shutil.copyfile(os.path.join(ROOT, "benchmarks", name), os.path.join(HERE, name))

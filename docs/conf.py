"""Sphinx configuration for the torchrl_fl documentation.

Build (offline, warnings are errors)::

    sphinx-build -W -b html docs docs/_build/html

Environment variables:

- ``TORCHRL_FL_INTERSPHINX=1`` links to the Python, NumPy, PyTorch, TensorDict,
  TorchRL and Gymnasium docs (needs network; off by default so the build works
  offline).
- ``TORCHRL_FL_DOCS_EXECUTE=0`` renders the tutorials without running them (a
  quick build for editing prose; pages then have no outputs or figures).
- ``TORCHRL_FL_TUTORIAL_FRAMES`` and ``TORCHRL_FL_TUTORIAL_DIR`` are read by the
  tutorials themselves (training budget of tutorial 3 and where its runs go);
  the build sets a tiny budget unless one is given.
"""

from __future__ import annotations

import html
import os
import re
import sys
from pathlib import Path

DOCS_DIR = Path(__file__).resolve().parent
ROOT = DOCS_DIR.parent
sys.path.insert(0, str(ROOT))

import torchrl_fl  # noqa: E402

# The tutorials run inside the build: keep their budget tiny unless the caller
# asks for more, and keep their runs out of the source tree.
os.environ.setdefault("TORCHRL_FL_TUTORIAL_FRAMES", "2000")
os.environ.setdefault("TORCHRL_FL_TUTORIAL_DIR", str(DOCS_DIR / "_build" / "tutorial_runs"))
os.environ.setdefault("MPLBACKEND", "Agg")

project = "torchrl_fl"
author = "torchrl_fl developers"
copyright = "torchrl_fl developers"  # noqa: A001
release = getattr(torchrl_fl, "__version__", "0.1.0")
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
    "sphinx_copybutton",
    "sphinx_gallery.gen_gallery",
]

_INTERSPHINX = os.environ.get("TORCHRL_FL_INTERSPHINX", "0").lower() in ("1", "true", "yes")
if _INTERSPHINX:
    extensions.append("sphinx.ext.intersphinx")
    intersphinx_mapping = {
        "python": ("https://docs.python.org/3", None),
        "numpy": ("https://numpy.org/doc/stable", None),
        "torch": ("https://docs.pytorch.org/docs/stable", None),
        "tensordict": ("https://docs.pytorch.org/tensordict/stable", None),
        "torchrl": ("https://docs.pytorch.org/rl/stable", None),
        "gymnasium": ("https://gymnasium.farama.org", None),
        "networkx": ("https://networkx.org/documentation/stable", None),
    }

templates_path = ["_templates"]
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints"]
source_suffix = {".rst": "restructuredtext"}
root_doc = "index"
language = "en"

# -- autodoc / autosummary / napoleon ---------------------------------------
autosummary_generate = True
autosummary_imported_members = False
autodoc_default_options = {
    "members": True,
    "member-order": "bysource",
    "show-inheritance": True,
}
autodoc_typehints = "signature"
autodoc_class_signature = "mixed"
autodoc_preserve_defaults = True
autoclass_content = "class"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_include_init_with_doc = False
napoleon_use_rtype = False
napoleon_attr_annotations = True
# Attributes as :ivar: fields, so NamedTuple/dataclass fields are not documented twice.
napoleon_use_ivar = True
add_module_names = False
python_display_short_literal_types = True

# -- sphinx-gallery -----------------------------------------------------------
_EXECUTE = os.environ.get("TORCHRL_FL_DOCS_EXECUTE", "1").lower() not in ("0", "false", "no")

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "tutorials"),
    "gallery_dirs": "auto_tutorials",
    "filename_pattern": r"plot_",
    "ignore_pattern": r"__init__\.py",
    "plot_gallery": "True" if _EXECUTE else "False",
    "download_all_examples": False,
    "remove_config_comments": True,
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "capture_repr": ("__repr__",),
    "ignore_repr_types": r"matplotlib|tensordict|torch\.|Figure|Axes|Text|Line2D",
    "min_reported_time": 0,
    "show_memory": False,
    "show_signature": False,
    "line_numbers": False,
    "abort_on_example_error": False,
    "only_warn_on_example_error": False,
    # Off: sphinx-gallery's timing page loads jQuery and DataTables from CDNs, so offline
    # it shows a script error; each tutorial page states its own running time.
    "write_computation_times": False,
    "first_notebook_cell": None,
    "doc_module": ("torchrl_fl",),
    "backreferences_dir": None,
    # A string, not the class: the config must stay picklable (-W fails otherwise).
    "within_subsection_order": "FileNameSortKey",
}

# -- copy buttons: strip prompts from doctest and shell examples -----------
copybutton_prompt_text = r">>> |\.\.\. |\$ "
copybutton_prompt_is_regexp = True
copybutton_only_copy_prompt_lines = False

# -- math: MathML written at build time -----------------------------------------
# ``:math:`` and ``.. math::`` become MathML in the HTML itself (latex2mathml, pure
# Python), which browsers draw natively: no MathJax script to fetch, so formulas
# render offline, at build time and at view time. A formula latex2mathml cannot
# convert is a build warning (an error under -W), not raw TeX on the page.
html_math_renderer = "mathml"

#: A TeX command left as text in latex2mathml's output: one it does not know.
_UNCONVERTED = re.compile(r">[^<]*(\\[A-Za-z]+)")


def _mathml(node, latex: str, display: str) -> str:
    from latex2mathml.converter import convert
    from sphinx.util import logging

    try:
        mathml = convert(latex, display=display)
    except Exception as exc:  # noqa: BLE001 - any failure is reported with the formula
        logging.getLogger(__name__).warning(
            "cannot render math %r as MathML: %s", latex, exc, location=node
        )
        return f'<span class="math-error">{html.escape(latex)}</span>'
    unknown = _UNCONVERTED.search(mathml)
    if unknown:
        logging.getLogger(__name__).warning(
            "math %r: latex2mathml does not know %s", latex, unknown.group(1), location=node
        )
    return mathml


def _visit_math(self, node) -> None:
    from docutils import nodes

    self.body.append(self.starttag(node, "span", "", CLASS="math notranslate nohighlight"))
    self.body.append(_mathml(node, node.astext(), "inline"))
    self.body.append("</span>")
    raise nodes.SkipNode


def _visit_math_block(self, node) -> None:
    from docutils import nodes
    from sphinx.locale import _
    from sphinx.util.math import get_node_equation_number

    self.body.append(self.starttag(node, "div", CLASS="math notranslate nohighlight"))
    if node["number"]:
        self.body.append(f'<span class="eqno">({get_node_equation_number(self, node)})')
        self.add_permalink_ref(node, _("Link to this equation"))
        self.body.append("</span>")
    for part in node.astext().split("\n\n"):  # blank-line separated equations
        if part.strip():
            self.body.append(_mathml(node, part, "block"))
    self.body.append("</div>\n")
    raise nodes.SkipNode


# -- HTML --------------------------------------------------------------------
html_theme = "furo"
html_title = f"torchrl_fl {release}"
html_static_path = ["_static"]
html_css_files = ["custom.css"]
html_show_sourcelink = True
html_theme_options = {
    "sidebar_hide_name": False,
    "navigation_with_keys": True,
}
pygments_style = "friendly"
pygments_dark_style = "monokai"


# -- CLI help pages ------------------------------------------------------------
#: (file stem, argv) of each ``torchrl-fl`` help text shown on the CLI page.
CLI_COMMANDS = (
    ("torchrl-fl", []),
    ("run", ["run"]),
    ("sweep", ["sweep"]),
    ("train", ["train"]),
    ("evaluate", ["evaluate"]),
    ("plot", ["plot"]),
    ("constraints-list", ["constraints", "list"]),
    ("constraints-describe", ["constraints", "describe"]),
)


def _write_cli_help(app) -> None:
    """Write ``torchrl-fl ... --help`` into generated/cli/*.txt for the CLI page."""
    import contextlib
    import io

    from torchrl_fl.experiments.cli import build_parser

    out = DOCS_DIR / "generated" / "cli"
    out.mkdir(parents=True, exist_ok=True)
    old_columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "88"
    try:
        for stem, argv in CLI_COMMANDS:
            buffer = io.StringIO()
            with contextlib.redirect_stdout(buffer), contextlib.suppress(SystemExit):
                build_parser().parse_args([*argv, "--help"])
            text = buffer.getvalue()
            if not text.strip():
                raise RuntimeError(f"`torchrl-fl {' '.join(argv)} --help` printed nothing")
            path = out / f"{stem}.txt"
            if not path.exists() or path.read_text() != text:  # unchanged: no rebuild
                path.write_text(text)
    finally:
        if old_columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old_columns


# -- one object, several public names -----------------------------------------
# An object is documented once (viewcode needs one documented name per source
# module), but docstrings and pages refer to it by any name it is importable
# under: ``torchrl_fl.ConstraintEnforcer`` and ``torchrl_fl.modules.ConstraintEnforcer``,
# ``torchrl_fl.Constraint`` and ``torchrl_fl.constraint.Constraint``. An
# unresolved Python reference is retried under the documented name of the same
# object.


def _import_object(path: str):
    """The object a dotted path names (module, then attributes), or None."""
    import importlib

    parts = path.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except Exception:  # noqa: BLE001 - any import failure means "not this prefix"
            continue
        try:
            for attr in parts[split:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


def _object_key(obj):
    module = getattr(obj, "__module__", None)
    qualname = getattr(obj, "__qualname__", None)
    if module and qualname:
        return module, qualname
    return None


def _documented_names(env) -> dict:
    """(module, qualname) of each documented torchrl_fl object -> its documented name."""
    cache = getattr(env, "_torchrl_fl_documented", None)
    if cache is None:
        cache = {}
        for name in env.get_domain("py").objects:
            if not name.startswith("torchrl_fl."):
                continue
            key = _object_key(_import_object(name))
            if key is not None:
                cache.setdefault(key, name)
        env._torchrl_fl_documented = cache
    return cache


def _documented_name(env, target: str):
    key = _object_key(_import_object(target))
    return None if key is None else _documented_names(env).get(key)


def _resolve_alias(app, env, node, contnode):
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if not target.startswith("torchrl_fl."):
        module = node.get("py:module") or ""
        if not module.startswith("torchrl_fl") or not target:
            return None
        target = f"{module}.{target}"
    documented = _documented_name(env, target)
    if documented is None and "." in target:  # an attribute of a documented object
        parent, attr = target.rsplit(".", 1)
        owner = _documented_name(env, parent)
        documented = None if owner is None else f"{owner}.{attr}"
    if documented is None or documented == target:
        return None
    domain = env.get_domain("py")
    node = node.deepcopy()
    node["reftarget"] = documented
    return domain.resolve_xref(
        env, node.get("refdoc"), app.builder, node.get("reftype"), documented, node, contnode
    )


def _forget_documented(app, env, *args):
    env._torchrl_fl_documented = None


def _clean_generated(app) -> None:
    """Remove what the last build generated: a stale page would fail ``-W`` or be shown."""
    import shutil

    shutil.rmtree(DOCS_DIR / "generated", ignore_errors=True)
    # Timing pages an earlier build wrote with write_computation_times on.
    for stale in (DOCS_DIR / "sg_execution_times.rst",
                  DOCS_DIR / sphinx_gallery_conf["gallery_dirs"] / "sg_execution_times.rst"):
        stale.unlink(missing_ok=True)


def _drop_object_base(app, name, obj, options, bases) -> None:
    """``Bases: object`` says nothing; keep the line for real base classes only."""
    bases[:] = [base for base in bases if base is not object]


def _drop_empty_bases(app, doctree) -> None:
    """Remove the ``Bases:`` paragraph left empty by :func:`_drop_object_base`."""
    from docutils import nodes
    from sphinx import addnodes

    for content in doctree.findall(addnodes.desc_content):
        for paragraph in list(content.children[:1]):
            if isinstance(paragraph, nodes.paragraph) and paragraph.astext().strip() == "Bases:":
                content.remove(paragraph)


def setup(app):
    app.connect("autodoc-process-bases", _drop_object_base)
    app.connect("doctree-read", _drop_empty_bases)
    app.connect("builder-inited", _clean_generated, priority=100)  # before autosummary
    app.connect("builder-inited", _write_cli_help)
    app.connect("env-updated", _forget_documented)
    app.connect("missing-reference", _resolve_alias)
    app.add_html_math_renderer("mathml", (_visit_math, None), (_visit_math_block, None))

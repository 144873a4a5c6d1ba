"""The documentation is real: docstring examples, tutorials, the built site.

- every docstring example runs (``pytest --doctest-modules torchrl_fl``);
- the code blocks of the quickstart pages run;
- every tutorial runs as a script and as a notebook (jupytext + nbclient) at a
  tiny training budget, and prints what it claims;
- ``sphinx-build -W`` builds the site (executing the tutorials), headless
  Chromium renders the index and every tutorial page with its title, and no
  local link or image in the built HTML is broken.

The slow tests carry the ``docs`` marker (``pytest -m "not docs"`` skips them).
Chromium is required, not optional: without it the browser test fails with the
command that installs it.
"""

from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TUTORIALS_DIR = ROOT / "tutorials"
TUTORIALS = sorted(TUTORIALS_DIR.glob("plot_*.py"))
GALLERY = "auto_tutorials"

#: Frames per training run in the tutorials when the tests run them.
TINY_FRAMES = "2000"

#: What each tutorial must print: evidence that it computed what its text claims.
EXPECTED_OUTPUT = {
    "plot_01_quickstart.py": [
        "Q-actor + enforcer: 0 violations",
        "actions before the first violation: ['l', 'r', 'l', 'r']",
    ],
    "plot_02_writing_constraints.py": [
        "is a dead end: True",
        "after 'l r', allowed [l, r]: one-step [True, True] lookahead [False, True]",
        "dead ends alone: [] []",
    ],
    "plot_03_augmentation_and_enforcer.py": [
        "violations with the enforcer: 0\n",
    ],
    "plot_04_reproducing_the_paper.py": [
        "torchrl-fl train",
    ],
    "plot_05_state_conditioned_constraints.py": [
        "under x, allowed [n, f]: one-step [True, True] lookahead [False, True]",
        "violations with the enforcer: 0\n",
    ],
    "plot_06_masked_ppo_and_lagrangian.py": [
        "masked PPO, violations in training: 0\n",
        "run: MinAtar-Breakout-v1__ppo-lagrangian__no-1d-dithering__s0",
    ],
}

CHROMIUM_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
INSTALL_CHROMIUM = (
    "Headless Chromium is needed for the browser check of the built docs and was not found "
    f"(looked for {', '.join(CHROMIUM_CANDIDATES)} on PATH). Install it with: "
    "apt-get update && apt-get install -y chromium"
)


def _env(run_dir: Path) -> dict[str, str]:
    """Environment for a tutorial run: tiny budget, runs in ``run_dir``, no display.

    Temporary files go under ``run_dir`` too (``TMPDIR``), so the examples' ``mkdtemp``
    folders are removed with pytest's own temporary folders.
    """
    env = dict(os.environ)
    tmp = run_dir / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    env["TMPDIR"] = str(tmp)
    env["MPLBACKEND"] = "Agg"
    env["TORCHRL_FL_TUTORIAL_FRAMES"] = TINY_FRAMES
    env["TORCHRL_FL_TUTORIAL_DIR"] = str(run_dir)
    env["TORCHRL_FL_INTERSPHINX"] = "0"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _require(module: str):
    """Import a docs dependency, or fail (not skip) saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        pytest.fail(
            f"{module} is needed by the docs tests: pip install -e '.[docs]'"
        )


def _tail(text: str, n: int = 6000) -> str:
    return text if len(text) <= n else "...\n" + text[-n:]


def _title_of(tutorial: Path) -> str:
    """The first line of a tutorial's docstring: its page title."""
    source = tutorial.read_text()
    match = re.search(r'"""\s*\n(.+?)\n=+', source)
    assert match, f"{tutorial.name} has no reST title in its docstring"
    return match.group(1).strip()


def _check_output(tutorial: Path, output: str) -> None:
    for expected in EXPECTED_OUTPUT[tutorial.name]:
        assert expected in output, (
            f"{tutorial.name} did not print {expected!r}; its output ends with:\n{_tail(output)}"
        )


# ---------------------------------------------------------------- docstrings


def test_every_tutorial_has_expected_output():
    assert TUTORIALS, "no tutorials found in tutorials/"
    assert sorted(EXPECTED_OUTPUT) == [t.name for t in TUTORIALS]


def test_docstring_examples_run(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "--doctest-modules", "torchrl_fl", "-q",
         "-p", "no:cacheprovider", "--no-header"],
        cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=600,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"doctests failed:\n{_tail(output)}"
    passed = re.search(r"(\d+) passed", output)
    assert passed and int(passed.group(1)) > 0, _tail(output)


def _python_blocks(rst: Path) -> list[str]:
    """The bodies of the ``.. code-block:: python`` directives of a reST page."""
    blocks, lines = [], rst.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].strip() == ".. code-block:: python":
            i += 1
            body = []
            while i < len(lines) and (not lines[i].strip() or lines[i].startswith("   ")):
                body.append(lines[i][3:])
                i += 1
            blocks.append("\n".join(body).strip() + "\n")
        else:
            i += 1
    return blocks


@pytest.mark.docs
@pytest.mark.parametrize("page", ["index.rst", "quickstart.rst"])
def test_page_code_blocks_run(page, tmp_path):
    blocks = _python_blocks(DOCS / page)
    assert blocks, f"{page} has no python code blocks"
    script = tmp_path / "blocks.py"
    script.write_text("\n".join(blocks))
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=_env(tmp_path),
        capture_output=True, text=True, timeout=300,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"a code block of {page} failed:\n{_tail(output)}"


# ----------------------------------------------------------------- tutorials


@pytest.mark.docs
@pytest.mark.parametrize("tutorial", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_runs_as_script(tutorial, tmp_path):
    proc = subprocess.run(
        [sys.executable, tutorial.name], cwd=TUTORIALS_DIR, env=_env(tmp_path),
        capture_output=True, text=True, timeout=600,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{tutorial.name} failed as a script:\n{_tail(output)}"
    _check_output(tutorial, proc.stdout)


def _notebook_text(nb) -> str:
    parts = []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                parts.append(out.get("text", ""))
            elif "data" in out:
                parts.append(out["data"].get("text/plain", ""))
    return "".join(parts)


@pytest.mark.docs
@pytest.mark.parametrize("tutorial", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_runs_as_notebook(tutorial, tmp_path, monkeypatch):
    jupytext = _require("jupytext")
    nbclient = _require("nbclient")
    _require("ipykernel")
    nb = jupytext.read(tutorial, fmt="py:sphinx")
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    markdown_cells = [c for c in nb.cells if c.cell_type == "markdown"]
    assert len(code_cells) > 2 and len(markdown_cells) > 2, "the notebook lost its cells"
    for name, value in _env(tmp_path).items():
        monkeypatch.setenv(name, value)
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3",
        resources={"metadata": {"path": str(TUTORIALS_DIR)}},
    )
    client.execute()
    _check_output(tutorial, _notebook_text(nb))


# ------------------------------------------------------------ the built site


@pytest.fixture(scope="session")
def built_site(tmp_path_factory) -> Path:
    """Build the site once, as CI does: ``sphinx-build -W``, tutorials executed."""
    for name in ("sphinx", "sphinx_gallery", "furo", "sphinx_copybutton"):
        _require(name)
    out = tmp_path_factory.mktemp("site") / "html"
    run_dir = tmp_path_factory.mktemp("site_runs")
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", str(DOCS), str(out)],
        cwd=ROOT, env=_env(run_dir), capture_output=True, text=True, timeout=900,
    )
    elapsed = time.monotonic() - start
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"sphinx-build -W failed after {elapsed:.0f} s:\n{_tail(output)}"
    sys.stderr.write(f"\n[test_docs] sphinx-build took {elapsed:.1f} s\n")
    return out


def _chromium() -> str:
    for name in CHROMIUM_CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    pytest.fail(INSTALL_CHROMIUM)


def _render(page: Path) -> str:
    """The DOM of ``page`` after headless Chromium loaded it."""
    chromium = _chromium()
    with tempfile.TemporaryDirectory(prefix="chromium-") as profile:
        proc = subprocess.run(
            [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--dump-dom",
             page.as_uri()],
            capture_output=True, text=True, timeout=120,
        )
    assert proc.returncode == 0, f"chromium failed on {page}:\n{_tail(proc.stderr)}"
    assert "<html" in proc.stdout, f"chromium rendered nothing for {page}:\n{_tail(proc.stderr)}"
    return proc.stdout


class _Page(HTMLParser):
    """Collects a page's title, first h1, ids, and local href/src references."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.title = ""
        self.h1 = ""
        self.ids: set[str] = set()
        self.refs: list[tuple[str, str]] = []
        self.images: list[str] = []
        self._in: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if attrs.get("id"):
            self.ids.add(attrs["id"])
        if tag == "a" and attrs.get("name"):
            self.ids.add(attrs["name"])
        for attr in ("href", "src"):
            if attrs.get(attr):
                self.refs.append((tag, attrs[attr]))
        if tag == "img" and attrs.get("src"):
            self.images.append(attrs["src"])
        if tag in ("title", "h1"):
            self._in.append(tag)

    def handle_endtag(self, tag):
        if self._in and self._in[-1] == tag:
            self._in.pop()

    def handle_data(self, data):
        if "title" in self._in:
            self.title += data
        elif "h1" in self._in:
            self.h1 += data


def _parse(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


def _local_target(page: Path, ref: str) -> tuple[Path, str] | None:
    """The file (and fragment) a local reference points to; None for external ones."""
    parts = urlsplit(ref)
    if parts.scheme or parts.netloc or ref.startswith("//"):
        return None  # http(s), mailto, data, javascript, ...
    if not parts.path:
        return page, parts.fragment  # "#anchor" on the same page
    target = (page.parent / unquote(parts.path)).resolve()
    if parts.path.endswith("/") or target.is_dir():
        target = target / "index.html"
    return target, parts.fragment


def _pages_to_open(site: Path) -> dict[Path, str]:
    """The pages the browser must render, with the title each must show."""
    pages = {site / "index.html": "torchrl_fl", site / GALLERY / "index.html": "Tutorials"}
    for tutorial in TUTORIALS:
        pages[site / GALLERY / f"{tutorial.stem}.html"] = _title_of(tutorial)
    pages[site / "semantics.html"] = "Semantics"
    pages[site / "comparison.html"] = "Comparison"
    return pages


@pytest.mark.docs
def test_site_renders_in_headless_chromium(built_site):
    for page, title in _pages_to_open(built_site).items():
        assert page.is_file(), f"{page.relative_to(built_site)} was not built"
        dom = _parse(_render(page))
        assert title in dom.title, f"{page.name}: title {dom.title!r}, expected {title!r}"
        assert title in dom.h1, (
            f"{page.name}: heading {dom.h1!r}, expected {title!r}"
        )
        assert "Traceback (most recent call last)" not in dom.h1
    for tutorial in TUTORIALS:
        page = built_site / GALLERY / f"{tutorial.stem}.html"
        refs = [ref for _, ref in _parse(page.read_text()).refs]
        assert any(r.endswith(f"{tutorial.stem}.ipynb") for r in refs), (
            f"{page.name} has no notebook download link"
        )
        assert any(r.endswith(f"{tutorial.stem}.py") for r in refs), (
            f"{page.name} has no script download link"
        )


@pytest.mark.docs
def test_tutorial_pages_show_their_figures(built_site):
    for name in ("plot_01_quickstart", "plot_02_writing_constraints",
                 "plot_03_augmentation_and_enforcer"):
        page = built_site / GALLERY / f"{name}.html"
        images = [src for src in _parse(page.read_text()).images if "sphx_glr_" in src]
        assert images, f"{page.name} shows no figure: did the tutorial run in the build?"


@pytest.mark.docs
def test_no_broken_local_links_or_images(built_site):
    pages = sorted(built_site.rglob("*.html"))
    assert len(pages) > 10
    parsed = {page.resolve(): _parse(page.read_text(errors="replace")) for page in pages}
    broken = []
    for page, doc in parsed.items():
        for tag, ref in doc.refs:
            target = _local_target(page, ref)
            if target is None:
                continue
            path, fragment = target
            where = f"{page.relative_to(built_site.resolve())}: <{tag}> {ref!r}"
            if not path.exists():
                broken.append(f"{where} -> missing file")
            elif fragment and path in parsed and fragment not in parsed[path].ids:
                broken.append(f"{where} -> no element with id {fragment!r}")
    assert not broken, f"{len(broken)} broken local references:\n" + "\n".join(broken[:50])

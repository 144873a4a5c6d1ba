"""The documentation is real: docstring examples, tutorials, the built site.

- every docstring example runs (``pytest --doctest-modules torchrl_fl``);
- the code blocks of the quickstart pages run;
- every tutorial runs as a script and as a notebook (jupytext + nbclient) at a
  tiny training budget, and prints what it claims;
- ``sphinx-build -W`` builds the site (executing the tutorials), and no local
  link or image in the built HTML is broken;
- one headless Chromium opens every built page and reads what a reader sees
  (the rendered text, CSS-generated text included, outside code blocks): the
  index and the tutorials show their titles, and no page shows an error box
  (docutils system messages, Furo's table-of-contents error), unrendered TeX
  (``\\(``, ``$$``, ``\\subseteq``), raw reST markup, a broken image, an empty
  section or cut-off text, fetches anything from the network, or throws a
  script error.

The slow tests carry the ``docs`` marker (``pytest -m "not docs"`` skips them).
Chromium is required, not optional: without it the browser test fails with the
command that installs it.
"""

from __future__ import annotations

import fcntl
import importlib
import json
import os
import re
import select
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
    "plot_07_continuous_control.py": [
        "the preset's DFA is ours: True",
        "violations with the projection: 0\n",
        "log-probabilities recomputed from the stored actions match the recorded ones: True",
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
@pytest.mark.parametrize("page", ["index.rst", "quickstart.rst", "sb3.rst"])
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
    for name in ("sphinx", "sphinx_gallery", "furo", "sphinx_copybutton", "latex2mathml"):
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


class _Chromium:
    """One headless Chromium, driven over the DevTools protocol on a pipe.

    With ``--remote-debugging-pipe`` Chromium reads commands on its fd 3 and
    writes replies and events on its fd 4, each a JSON object ended by a NUL
    byte. One browser opens every page of the site in turn (a process per page
    would take minutes), with nothing beyond the standard library.
    """

    def __init__(self, profile: str, timeout: float = 120.0) -> None:
        self.timeout = timeout
        child_in, self._to_child = os.pipe()
        self._from_child, child_out = os.pipe()

        def wire_fds() -> None:  # in the child, before exec: the pipe ends become fds 3 and 4
            high_in = fcntl.fcntl(child_in, fcntl.F_DUPFD, 10)
            high_out = fcntl.fcntl(child_out, fcntl.F_DUPFD, 10)
            os.dup2(high_in, 3)
            os.dup2(high_out, 4)

        self._stderr = tempfile.TemporaryFile()
        self._process = subprocess.Popen(
            [_chromium(), *CHROMIUM_FLAGS, "--remote-debugging-pipe",
             f"--user-data-dir={profile}", "--window-size=1280,1000", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
            pass_fds=(3, 4), preexec_fn=wire_fds,
        )
        os.close(child_in)
        os.close(child_out)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []
        try:
            target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            self._session = self.send(
                "Target.attachToTarget", {"targetId": target, "flatten": True}
            )["sessionId"]
            for domain in ("Page", "Network", "Runtime"):
                self.send(f"{domain}.enable", session=self._session)
            self.send("Emulation.setDeviceMetricsOverride",
                      {"width": 1280, "height": 1000, "deviceScaleFactor": 1, "mobile": False},
                      session=self._session)
        except BaseException:
            self.close()
            raise

    def _stderr_tail(self) -> str:
        self._stderr.seek(0)
        return _tail(self._stderr.read().decode(errors="replace"), 3000)

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"chromium did not answer in time:\n{self._stderr_tail()}")
            ready, _, _ = select.select([self._from_child], [], [], remaining)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium closed its pipe:\n{self._stderr_tail()}")
                self._buffer += chunk
        message, _, self._buffer = self._buffer.partition(b"\0")
        return json.loads(message)

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send one command and wait for its reply; events read meanwhile are kept."""
        self._next_id += 1
        command = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            command["sessionId"] = session
        data = json.dumps(command).encode() + b"\0"
        while data:
            data = data[os.write(self._to_child, data):]
        deadline = time.monotonic() + self.timeout
        while True:
            message = self._read(deadline)
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"chromium: {method} failed: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def _wait_for(self, method: str) -> dict:
        deadline = time.monotonic() + self.timeout
        while True:
            for event in self.events:
                if event.get("method") == method and event.get("sessionId") == self._session:
                    return event
            self.events.append(self._read(deadline))

    def open(self, page: Path) -> dict:
        """Load ``page``, run :data:`READ_PAGE` in it, and add what the page loaded."""
        self.events.clear()
        self.send("Page.navigate", {"url": page.as_uri()}, session=self._session)
        self._wait_for("Page.loadEventFired")
        result = self.send(
            "Runtime.evaluate",
            {"expression": READ_PAGE, "awaitPromise": True, "returnByValue": True},
            session=self._session,
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"reading {page} failed: {result['exceptionDetails']}")
        seen = result["result"]["value"]
        mine = [e for e in self.events if e.get("sessionId") == self._session]
        urls = {e["params"]["requestId"]: e["params"]["request"]["url"]
                for e in mine if e.get("method") == "Network.requestWillBeSent"}
        seen["requests"] = sorted(set(urls.values()))
        seen["failedLoads"] = [
            f"{urls.get(e['params']['requestId'], '?')} ({e['params'].get('errorText', '')})"
            for e in mine if e.get("method") == "Network.loadingFailed"
        ]
        seen["scriptErrors"] = [
            e["params"]["exceptionDetails"].get("exception", {}).get("description")
            or e["params"]["exceptionDetails"].get("text", "")
            for e in mine if e.get("method") == "Runtime.exceptionThrown"
        ]
        return seen

    def close(self) -> None:
        try:
            self.send("Browser.close")
        except (OSError, RuntimeError, TimeoutError):
            pass
        try:
            self._process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        os.close(self._to_child)
        os.close(self._from_child)
        self._stderr.close()


#: Run in every loaded page: what a reader sees there. Text inside code blocks and
#: inline literals is left out (code may hold backslashes and ``..``); CSS-generated
#: text (``::before``/``::after``) is read too, since Furo writes its
#: table-of-contents error that way.
READ_PAGE = r"""
(async () => {
  const CODE = "pre, code, kbd, samp, tt, .highlight, script, style, noscript, textarea";
  const shown = new Map();
  const isShown = (el) => {
    if (!shown.has(el)) {
      shown.set(el, el.checkVisibility({opacityProperty: true, visibilityProperty: true})
                    && el.getClientRects().length > 0);
    }
    return shown.get(el);
  };
  const describe = (el) => {  // <tag#id.class> under "its section's heading"
    const classes = typeof el.className === "string" ? el.className.trim().split(/\s+/) : [];
    const tag = [el.tagName.toLowerCase(), el.id ? "#" + el.id : "",
                 ...classes.filter(Boolean).map((c) => "." + c)].join("");
    const heading = el.closest("section")?.querySelector("h1, h2, h3, h4, h5, h6");
    const title = heading?.textContent.replace(/[#¶]\s*$/, "").trim();
    return `<${tag}>` + (title ? ` under "${title}"` : "");
  };
  const texts = [], generated = [];
  const walker = document.createTreeWalker(
    document.body, NodeFilter.SHOW_ELEMENT | NodeFilter.SHOW_TEXT,
    {acceptNode: (node) => node.nodeType === Node.ELEMENT_NODE && node.matches(CODE)
      ? NodeFilter.FILTER_REJECT : NodeFilter.FILTER_ACCEPT},
  );
  for (let node = walker.nextNode(); node; node = walker.nextNode()) {
    if (node.nodeType === Node.TEXT_NODE) {
      if (node.data.trim() && isShown(node.parentElement)) texts.push(node.data);
      continue;
    }
    if (!isShown(node)) continue;
    for (const pseudo of ["::before", "::after"]) {
      const content = getComputedStyle(node, pseudo).content;
      if (content && content.startsWith('"') && content.length > 3) {
        generated.push(`${describe(node)}${pseudo}: ${content.slice(1, -1)}`);
      }
    }
  }
  const marked = [...document.querySelectorAll(".system-message, .problematic")]
    .filter(isShown).map((el) => `${describe(el)}: ${el.innerText.trim().slice(0, 200)}`);
  const images = [...document.images];
  const brokenImages = [];
  await Promise.all(images.map(async (img) => {
    img.loading = "eager";
    const ok = await Promise.race([
      img.decode().then(() => img.naturalWidth > 0, () => false),
      new Promise((resolve) => setTimeout(() => resolve(false), 10000)),
    ]);
    if (!ok) brokenImages.push(img.getAttribute("src"));
  }));
  const emptySections = [...document.querySelectorAll("article section")].filter((section) =>
    ![...section.children].some((child) => !/^H[1-6]$/.test(child.tagName)
      && (child.innerText.trim() || child.querySelector("img, svg, math, table, iframe, video")))
  ).map(describe);
  const cutOff = [];
  const clips = (v) => v === "hidden" || v === "clip";
  for (const el of document.querySelectorAll("article *")) {
    const style = getComputedStyle(el);
    const clipsX = clips(style.overflowX) || style.textOverflow === "ellipsis";
    if (!clipsX && !clips(style.overflowY)) continue;
    if (!(clipsX && el.scrollWidth > el.clientWidth + 1)
        && !(clips(style.overflowY) && el.scrollHeight > el.clientHeight + 1)) continue;
    if (el.closest(CODE) || !isShown(el) || !el.textContent.trim()) continue;
    cutOff.push(`${describe(el)}: ${el.innerText.trim().slice(0, 80)}`);
  }
  const root = document.documentElement;
  if (root.scrollWidth > root.clientWidth + 1) {
    cutOff.push(`the page is ${root.scrollWidth}px wide in a ${root.clientWidth}px window`);
  }
  return {
    title: document.title,
    h1: document.querySelector("article h1, h1")?.innerText.replace(/[#¶]\s*$/, "").trim() || "",
    text: texts.join(" "),
    generated, marked, images: images.length, brokenImages, emptySections, cutOff,
  };
})()
"""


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


@pytest.fixture(scope="session")
def rendered_site(built_site, tmp_path_factory) -> dict[str, dict]:
    """What one headless Chromium shows on every built page, by path in the site."""
    pages = sorted(built_site.rglob("*.html"))
    assert len(pages) > 10, f"only {len(pages)} pages were built"
    return _read_site(built_site, pages, tmp_path_factory.mktemp("chromium-profile"))


def _read_site(site: Path, pages: list[Path], profile: Path) -> dict[str, dict]:
    start = time.monotonic()
    browser = _Chromium(str(profile))
    try:
        seen = {page.relative_to(site).as_posix(): browser.open(page) for page in pages}
    finally:
        browser.close()
    sys.stderr.write(
        f"\n[test_docs] chromium read {len(seen)} pages in {time.monotonic() - start:.1f} s\n"
    )
    return seen


#: Unrendered TeX in what a reader sees: math delimiters, ``$$``, TeX commands
#: (``\subseteq``), braced sub- and superscripts (``2^{21}``).
RAW_TEX = re.compile(r"\\[()\[\]]|\$\$|\\[A-Za-z]{2,}|[\^_]\{")
#: docutils' system messages ("System Message: ERROR/3") and Furo's error boxes.
ERROR_TEXT = re.compile(r"\b(?:ERROR|SEVERE|CRITICAL|WARNING)\b|System Message")
#: reST that was shown instead of parsed: a directive, a role, a ``literal``.
RAW_REST = re.compile(r"(?:^|\s)\.\. [A-Za-z][\w:-]*::|:(?:[a-z]+:)?[a-z]+:`|``")


def _matches(pattern: re.Pattern, text: str, limit: int = 3) -> list[str]:
    """Up to ``limit`` distinct matches of ``pattern`` in ``text``, each with its context."""
    found: list[str] = []
    shown_to = -1
    for match in pattern.finditer(text):
        if match.start() < shown_to:
            continue  # already in the last context shown
        shown_to = match.end() + 40
        found.append(" ".join(text[max(0, match.start() - 40):shown_to].split()))
        if len(found) == limit:
            break
    return found


def _shown(pattern: re.Pattern, seen: dict) -> list[str]:
    """Where a page shows ``pattern``: in its text (in context) or in CSS-generated text."""
    return _matches(pattern, seen["text"]) + [
        generated[:200] for generated in seen["generated"] if pattern.search(generated)
    ]


def _report(problems: dict[str, list[str]], what: str) -> str:
    lines = [f"{len(problems)} pages show {what}:"]
    for page, items in sorted(problems.items())[:30]:
        lines.append(f"  {page}:")
        lines.extend(f"    {item}" for item in items[:5])
    return "\n".join(lines)


def _check_pages(rendered_site, find, what: str) -> None:
    problems = {page: found for page, seen in rendered_site.items() if (found := find(seen))}
    assert not problems, _report(problems, what)


@pytest.mark.docs
def test_site_renders_in_headless_chromium(built_site, rendered_site):
    for page, title in _pages_to_open(built_site).items():
        path = page.relative_to(built_site).as_posix()
        assert path in rendered_site, f"{path} was not built"
        seen = rendered_site[path]
        assert title in seen["title"], f"{path}: title {seen['title']!r}, expected {title!r}"
        assert title in seen["h1"], f"{path}: heading {seen['h1']!r}, expected {title!r}"
        assert "Traceback (most recent call last)" not in seen["h1"]
    blank = [page for page, seen in rendered_site.items() if not seen["text"].strip()]
    assert not blank, f"pages that show no text: {blank}"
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
def test_no_page_shows_an_error_box(rendered_site):
    _check_pages(
        rendered_site,
        lambda seen: seen["marked"] + _shown(ERROR_TEXT, seen),
        "an error or warning box",
    )


@pytest.mark.docs
def test_no_page_shows_raw_tex(rendered_site):
    _check_pages(
        rendered_site,
        lambda seen: _shown(RAW_TEX, seen),
        "unrendered TeX",
    )


@pytest.mark.docs
def test_math_is_rendered(rendered_site):
    """The formulas read as mathematics, offline: C ⊆ Σ*, 2 to the 21."""
    text = "".join(rendered_site["semantics.html"]["text"].split())
    for formula in ("C⊆Σ*", "221states", "M=(Q,Σ,δ,q0,F)"):
        assert formula in text, f"semantics.html does not show {formula!r} as rendered math"


@pytest.mark.docs
def test_no_page_shows_raw_markup(rendered_site):
    _check_pages(rendered_site, lambda seen: _matches(RAW_REST, seen["text"]), "raw reST markup")


@pytest.mark.docs
def test_every_image_loads(rendered_site):
    _check_pages(rendered_site, lambda seen: seen["brokenImages"], "images that do not load")


@pytest.mark.docs
def test_no_section_is_empty(rendered_site):
    _check_pages(rendered_site, lambda seen: seen["emptySections"], "sections with no content")


@pytest.mark.docs
def test_no_text_is_cut_off(rendered_site):
    _check_pages(rendered_site, lambda seen: seen["cutOff"], "text cut off by its box")


@pytest.mark.docs
def test_pages_load_nothing_from_the_network(rendered_site):
    """The site works offline: every script, style, font and image is in the build."""
    local = ("file:", "data:", "blob:", "about:")
    _check_pages(
        rendered_site,
        lambda seen: [f"requests {url}" for url in seen["requests"] if not url.startswith(local)]
        + [f"failed to load {load}" for load in seen["failedLoads"]],
        "what a reader offline would miss",
    )


@pytest.mark.docs
def test_page_scripts_run_without_errors(rendered_site):
    _check_pages(rendered_site, lambda seen: seen["scriptErrors"], "script errors")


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

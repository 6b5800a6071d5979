"""The documents: every relative link and image in README.md and docs/ resolves, no
development-history wording in the tree, docs/cli.md names every command and option of the
``jaxlns`` parser, and the mkdocs site builds with warnings as errors. No JAX: fast.

Anchors (``page.md#heading``) are checked against the headings of the Markdown page they point
to, slugged as the site's table of contents slugs them, except on the API reference page,
whose anchors are generated from the code by mkdocstrings (the mkdocs build checks those).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import subprocess
import sys
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]

_FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HTML_SRC = re.compile(r"""<(?:img|a)\b[^>]*?\b(?:src|href)=["']([^"']+)["']""", re.I)
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code: links there are not links."""
    return _CODE.sub("", _FENCE.sub("", text))


def _slug(heading: str) -> str:
    """The anchor Python-Markdown's toc extension (mkdocs's) gives a heading."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = text.replace("`", "").replace("*", "")
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def _anchors(page: Path) -> set[str]:
    return {_slug(h) for h in _HEADING.findall(_FENCE.sub("", page.read_text()))}


def _targets(page: Path) -> list[str]:
    text = _prose(page.read_text())
    return _LINK.findall(text) + _HTML_SRC.findall(text)


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def test_relative_links_and_images_resolve():
    bad = []
    for page in PAGES:
        for target in _targets(page):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                bad.append(f"{_rel(page)}: {target}: no such file")
                continue
            if page.is_relative_to(DOCS) and not dest.is_relative_to(DOCS):
                bad.append(f"{_rel(page)}: {target}: outside docs/ (the site sees only docs/; "
                           f"name such files as code)")
            if anchor and dest.suffix == ".md" and dest.name != "api.md":
                if anchor not in _anchors(dest):
                    bad.append(f"{_rel(page)}: {target}: no heading #{anchor} in {_rel(dest)}")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_links_are_found():
    """The link scanner sees the README's figure and its links into docs/ (a regex that
    matched nothing would pass the test above vacuously)."""
    targets = _targets(ROOT / "README.md")
    assert "docs/figures/planners_hard-s0-T100.png" in targets
    assert "docs/cli.md" in targets and len(targets) >= 10


# development-history wording: what a document or comment says about how the work went
_HISTORY = re.compile(
    r"\bsessions? \d"
    r"|\bsession-\d"
    r"|\bin (?:this |that |the |an? )?(?:earlier |later |previous |next |last )?session\b"
    r"|\b(?:earlier|later|previous|next|last) sessions?\b"
    r"|\bbefore" r"/now\b"
    r"|\ba correction\b"
    r"|\bpreviously\b"
    r"|\bwas [-+]?\d[\d.,]*\s*\S*,? now [-+]?\d",
    re.I,
)


def _history_files() -> list[Path]:
    files = [ROOT / "README.md", *DOCS.rglob("*.md")]
    files += [*(ROOT / "bench").rglob("*.py"), *(ROOT / "bench").rglob("*.md")]
    files += [*(ROOT / "jaxlns").rglob("*.py"), *(ROOT / "tests").rglob("*.py")]
    return sorted(f for f in files if f.resolve() != Path(__file__).resolve())


def test_no_development_history_wording():
    """The documents, docstrings and comments say what is, how it was measured, on what machine
    and when; how the work went belongs in commit messages."""
    hits = []
    for f in _history_files():
        for i, line in enumerate(f.read_text().splitlines(), 1):
            m = _HISTORY.search(line)
            if m:
                hits.append(f"{_rel(f)}:{i}: {m.group(0)!r}: {line.strip()[:100]}")
    assert not hits, "development-history wording:\n" + "\n".join(hits)


def test_history_pattern():
    # the examples are split into pieces so that this file does not itself hold the wording
    # that the tree-wide search above (and any outside grep) looks for
    for s in ("in sess" "ion 3", "sess" "ions 3-4 reported", "sess" "ion-6 policy",
              "bef" "ore/now", "A corr" "ection: x", "as prev" "iously",
              "was 5.7 s," " now 0.7 s", "an earlier sess" "ion"):
        assert _HISTORY.search(s), s
    for s in ('@pytest.fixture(scope="session")', "a session as a user runs it",
              "runs before the solve", "now returns"):
        assert not _HISTORY.search(s), s


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _section(text: str, name: str) -> str:
    m = re.search(rf"^## {re.escape(name)}\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert m, f"docs/cli.md: no section '## {name}'"
    return m.group(1)


def test_cli_page_names_every_command_and_option():
    from jaxlns import cli

    text = (DOCS / "cli.md").read_text()
    parser = cli.build_parser()
    commands = _subcommands(parser)
    assert {"generate", "solve", "check", "plot"} <= set(commands)
    missing = []
    for opt in (s for a in parser._actions for s in a.option_strings):
        if opt not in text:
            missing.append(f"jaxlns {opt}")
    for name, sub in commands.items():
        section = _section(text, name)
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):  # -h/--help: said once for all
                names = [s for s in action.option_strings if s not in text]
            else:
                names = [s for s in action.option_strings if s not in section]
                names += [f"{c} (a choice of {action.dest})" for c in action.choices or ()
                          if f"`{c}`" not in section]
            missing += [f"jaxlns {name} {n}" for n in names]
    for code in (cli.EXIT_OK, cli.EXIT_NO_PLAN, cli.EXIT_BAD_INPUT, cli.EXIT_INTERNAL,
                 cli.EXIT_INTERRUPTED):
        if not re.search(rf"^\| {code} \|", _section(text, "Exit codes"), re.M):
            missing.append(f"exit code {code}")
    assert not missing, "docs/cli.md does not name:\n" + "\n".join(missing)


_TOOLS = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")


def _missing_tools() -> list[str]:
    out = []
    for name in _TOOLS:
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            out.append(name)
    return out


@pytest.mark.skipif(bool(_missing_tools()), reason="the documentation tools are not installed "
                    "(pip install -e '.[docs]'); missing: " + ", ".join(_missing_tools()))
def test_mkdocs_builds_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet",
         "-f", str(ROOT / "mkdocs.yml"), "-d", str(tmp_path / "site")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stdout}\n{r.stderr}"
    assert (tmp_path / "site" / "api" / "index.html").exists()
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("jaxlns.solve.solve", "jaxlns.qp.batched.solve_fixed_batch",
                 "jaxlns.miqp.MIQPOptions"):
        assert f'id="{name}"' in api, name

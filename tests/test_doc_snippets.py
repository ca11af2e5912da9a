"""Every code block of README.md and docs/*.md runs as written (Sybil's document API, not its pytest plugin).

One test per markdown file, in a fresh temporary working directory. Per file:

* ```` ```python ```` blocks run in-process, in order, in one namespace (a later block sees an earlier one's names);
* ```` ```bash ```` blocks run with ``bash -e -o pipefail`` in the same directory, with this interpreter's ``bin``
  folder (the virtualenv's ``lidar-fg``) first on ``PATH``; a nonzero exit fails the test with the block's line,
  stdout and stderr;
* blocks in other languages (``text``, ``json``, ``csv``: layouts and output samples) are not executed, and a
  fence without a language, or with an unknown one, fails the test (it would otherwise go unchecked);
* ``<!-- skip: next "reason" -->`` skips the next block, ``<!-- skip: next if(not REAL_DATA, reason="...") -->``
  skips it when ``../shared/data/real`` is absent (``REAL_DATA`` is in every document's namespace); a skip
  without a reason fails the test. Skips are reserved for commands that bootstrap, recurse into the test suite,
  run benchmarks for minutes, or need the real recordings.

Blocks may also be ``<!-- invisible-code-block: python -->`` comments: set-up a reader does not need to see
(e.g. writing a tiny bag to import).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import unittest
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import REAL_DATA as REAL_DATA_DIR
from sybil import Document, Example, Sybil
from sybil.evaluators.skip import Skipper
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser
from sybil.parsers.markdown.lexers import RawFencedCodeBlockLexer

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
EXECUTED = ("python", "bash")
NOT_EXECUTED = ("text", "json", "csv")
BASH_TIMEOUT_S = 600


@dataclass
class Outcome:
    executed: list[tuple[int, str]] = field(default_factory=list)  # (line, language)
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (line, reason)


def _bash_evaluator(cwd: Path):
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""), "MPLBACKEND": "Agg"}

    def evaluate(example: Example) -> None:
        code = str(example.parsed)
        proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", code], cwd=cwd, env=env, capture_output=True,
                              text=True, timeout=BASH_TIMEOUT_S, check=False)
        if proc.returncode:
            raise AssertionError(
                f"{example.path}, line {example.line}: bash block exited with code {proc.returncode}\n"
                f"--- block\n{code}--- stdout\n{proc.stdout}--- stderr\n{proc.stderr}")

    return evaluate


def fence_languages(path: Path) -> list[tuple[int, str]]:
    """(line, info string) of every fenced code block of the markdown file ``path``."""
    text = path.read_text(encoding="utf-8")
    lexer = RawFencedCodeBlockLexer(info_pattern=re.compile(r"(?P<info>[^\n]*)$\n", re.MULTILINE))
    return [(text.count("\n", 0, region.start) + 1, region.lexemes["info"].strip())
            for region in lexer(Document(text, str(path)))]


def run_document(path: Path, cwd: Path, real_data: bool | None = None) -> Outcome:
    """Evaluate every example of ``path`` in order, with ``cwd`` as the bash blocks' working directory (the
    caller chdirs there for the python blocks). Raises on the first failing block, on a skip without a reason
    and on a fence whose language is neither executed nor known not to be. ``real_data``: the ``REAL_DATA``
    of the document's namespace (default: whether ``../shared/data/real`` exists)."""
    unknown = [(line, info) for line, info in fence_languages(path) if info not in EXECUTED + NOT_EXECUTED]
    if unknown:
        raise AssertionError(f"{path}: code blocks without a known language (use one of "
                             f"{EXECUTED + NOT_EXECUTED}) at lines {unknown}")
    sybil = Sybil(parsers=[PythonCodeBlockParser(), CodeBlockParser("bash", _bash_evaluator(cwd)), SkipParser()])
    document = sybil.parse(path)
    document.namespace["REAL_DATA"] = REAL_DATA_DIR.is_dir() if real_data is None else real_data
    outcome = Outcome()
    pending_skip = None
    for example in document:
        if isinstance(example.region.evaluator, Skipper):
            action, reason = example.parsed
            if action in ("start", "next") and not (reason or "").strip():
                raise AssertionError(f"{path}, line {example.line}: 'skip: {action}' needs a reason")
            pending_skip = example.line if action == "next" else None
            example.evaluate()
            continue
        try:
            example.evaluate()
        except unittest.SkipTest as e:
            outcome.skipped.append((example.line, str(e)))
        else:
            language = "python" if example.region.lexemes.get("arguments") == "python" else "bash"
            outcome.executed.append((example.line, language))
        pending_skip = None
    if pending_skip is not None:
        raise AssertionError(f"{path}, line {pending_skip}: a skip directive with no block after it")
    return outcome


@pytest.mark.parametrize("path", DOCUMENTS, ids=[str(p.relative_to(ROOT)) for p in DOCUMENTS])
def test_doc_snippets(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    outcome = run_document(path, tmp_path)
    for line, reason in outcome.skipped:
        print(f"{path.name}:{line}: skipped: {reason}")
    print(f"{path.name}: {len(outcome.executed)} blocks executed, {len(outcome.skipped)} skipped")


# --------------------------------------------------------------------------------------------- the runner itself
def _write(tmp_path: Path, text: str) -> Path:
    md = tmp_path / "doc.md"
    md.write_text(text, encoding="utf-8")
    return md


def test_runner_fails_on_failing_python_block(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    md = _write(tmp_path, "# t\n\n```python\nx = 1\n```\n\ntext\n\n```python\nassert x == 2, 'x is not 2'\n```\n")
    with pytest.raises(AssertionError, match="x is not 2"):
        run_document(md, tmp_path)


def test_runner_fails_on_failing_bash_block(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    md = _write(tmp_path, "# t\n\n```bash\necho fine\n```\n\n```bash\necho to-stdout\nfalse\necho never\n```\n")
    with pytest.raises(AssertionError, match=r"line 7: bash block exited with code 1") as ei:
        run_document(md, tmp_path)
    assert "to-stdout" in str(ei.value) and "never" not in str(ei.value).split("--- stdout")[1]
    # pipefail: a failing command inside a pipeline fails the block
    md = _write(tmp_path, "```bash\nfalse | cat\n```\n")
    with pytest.raises(AssertionError, match="exited with code 1"):
        run_document(md, tmp_path)


def test_runner_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """bash runs in the document's directory with this virtualenv first on PATH; python blocks share a namespace;
    text blocks are not run; skips need a reason and may depend on REAL_DATA."""
    monkeypatch.chdir(tmp_path)
    md = _write(tmp_path, (
        "```bash\necho hi > made_by_bash.txt\ncommand -v lidar-fg > which.txt\n```\n\n"
        "```python\nfrom pathlib import Path\nseen = Path('made_by_bash.txt').read_text()\n```\n\n"
        "```text\nthis is not run\n```\n\n"
        "```python\nassert seen == 'hi\\n'\n```\n\n"
        "<!-- skip: next \"a reason\" -->\n\n```bash\nfalse\n```\n\n"
        "<!-- skip: next if(not REAL_DATA, reason=\"no data\") -->\n\n```python\nassert REAL_DATA\n```\n"))
    outcome = run_document(md, tmp_path, real_data=False)
    assert Path((tmp_path / "which.txt").read_text().strip()).parent == Path(sys.executable).parent
    assert [line for line, _ in outcome.executed] == [1, 6, 15]
    assert outcome.skipped == [(21, "a reason"), (27, "no data")]
    outcome = run_document(md, tmp_path, real_data=True)
    assert [line for line, _ in outcome.executed] == [1, 6, 15, 27] and outcome.skipped == [(21, "a reason")]
    md = _write(tmp_path, "<!-- skip: next -->\n\n```bash\nfalse\n```\n")
    with pytest.raises(AssertionError, match="needs a reason"):
        run_document(md, tmp_path)
    md = _write(tmp_path, "```\nls\n```\n")
    with pytest.raises(AssertionError, match="without a known language"):
        run_document(md, tmp_path)

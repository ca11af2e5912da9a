"""The top-level API (issue 17 item 2): ``help(lidar_fg)`` shows a complete example, the names it uses exist and
are the library's own, and ``import lidar_fg`` imports none of the heavy dependencies."""

from __future__ import annotations

import importlib
import pydoc
import re
import subprocess
import sys
import textwrap

import lidar_fg


def _example() -> str:
    """The literal block after the docstring's ``::``: its indented (and blank) lines."""
    lines = []
    for line in lidar_fg.__doc__.split("::\n", 1)[1].splitlines():
        if line.strip() and not line.startswith("    "):
            break
        lines.append(line)
    return textwrap.dedent("\n".join(lines))


def test_every_top_level_name_is_the_library_object():
    for name, module in lidar_fg._LAZY.items():
        assert getattr(lidar_fg, name) is getattr(importlib.import_module(module), name), name
    assert set(lidar_fg._LAZY) <= set(dir(lidar_fg)) and set(lidar_fg._LAZY) <= set(lidar_fg.__all__)


def test_help_shows_a_complete_example_whose_names_exist():
    text = pydoc.render_doc(lidar_fg, renderer=pydoc.plaintext)
    for name in ("load_dataset", "synchronise", "detect", "write_report", "OnlineSynchronizer"):
        assert name in text
    code = _example()
    compile(code, "lidar_fg.__doc__", "exec")  # the example is valid Python
    used = set(re.findall(r"lidar_fg\.(\w+)", code))
    assert {"simulate", "load_dataset", "synchronise", "detect", "write_report"} <= used
    assert all(hasattr(lidar_fg, n) for n in used), used - {n for n in used if hasattr(lidar_fg, n)}


def test_import_is_light():
    code = "import sys, lidar_fg; print(sorted(m for m in ('open3d', 'gtsam', 'small_gicp') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"

"""Issue 14, item 2: no data loss and no reads or writes outside the dataset / output folder.

One regression test per case found: ``--overwrite`` with the output holding the source (attack, import),
a folder that is not an output of the command, scanner names that leave the dataset (``../victim``, absolute,
symlinked folders), ``import --scanner ../x``, and ``--out`` that is a file or lies inside the dataset.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.cli import main
from lidar_fg.errors import InputError
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.io.frames import write_frame
from lidar_fg.io.paths import MARKER, check_name, prepare_output, read_marker
from lidar_fg.types import ScannerInfo


def _dataset(root, frames: int = 4):
    with DatasetWriter(root, name="paths") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target", T_world_sensor=np.eye(4)))
        for k in range(frames):
            w.write_frame("ref", make_frame(200, stamp_ns=10**9 + k * 10**8, seed=k))
            w.write_frame("tgt", make_frame(200, stamp_ns=10**9 + k * 10**8 + 7, seed=k + 9))
    return root


def _files(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", ["../victim", "..", ".", "a/b", "/abs", "a\\b", "", "x\0y"])
def test_scanner_names_must_be_plain_folder_names(name):
    with pytest.raises(InputError, match="scanner name"):
        check_name(name, "scanner name")
    assert check_name("left_1.v2", "scanner name") == "left_1.v2"


def test_attack_overwrite_of_a_folder_holding_the_source_deletes_nothing(tmp_path, capsys):
    src = _dataset(tmp_path / "work" / "src")
    (tmp_path / "work" / "notes.txt").write_text("keep me")
    before = _files(tmp_path / "work")
    code = main(["attack", str(src), "--out", str(tmp_path / "work"), "--attack", "freeze:start=1,end=3",
                 "--overwrite", "--quiet"])
    assert code == 2 and "must not be, hold or lie inside the source" in capsys.readouterr().err
    assert _files(tmp_path / "work") == before


def test_import_overwrite_of_a_folder_holding_the_source_deletes_nothing(tmp_path, capsys):
    pcds = tmp_path / "work" / "pcds"
    pcds.mkdir(parents=True)
    for k in range(3):
        write_frame(pcds / f"{10**9 + k * 10**8}.pcd", make_frame(50, seed=k, extras=False))
    before = _files(tmp_path / "work")
    code = main(["import", str(pcds), "--out", str(tmp_path / "work"), "--overwrite"])
    assert code == 2 and "must not be, hold or lie inside the source" in capsys.readouterr().err
    assert _files(tmp_path / "work") == before


def test_overwrite_deletes_only_a_previous_output_of_the_same_command(tmp_path):
    src = _dataset(tmp_path / "src")
    other = tmp_path / "photos"
    other.mkdir()
    (other / "a.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(InputError, match="no lidar-fg command's output"):
        prepare_output(other, "attack", sources=(src,), overwrite=True)
    assert (other / "a.jpg").read_bytes() == b"\xff\xd8"
    with pytest.raises(InputError, match="holds `lidar-fg DatasetWriter`'s output"):
        prepare_output(src, "attack", overwrite=True)  # a dataset written by another command
    assert load_dataset(src).target is not None
    out = tmp_path / "attacked"
    assert main(["attack", str(src), "--out", str(out), "--attack", "freeze:start=1,end=3", "--quiet"]) == 0
    assert read_marker(out)["command"] == "attack"
    (out / "stale.txt").write_text("from the previous run")
    assert main(["attack", str(src), "--out", str(out), "--attack", "freeze:start=1,end=3", "--overwrite",
                 "--quiet"]) == 0
    assert not (out / "stale.txt").exists() and read_marker(out)["command"] == "attack"
    assert not (src / MARKER).exists() or read_marker(src)["command"] == "DatasetWriter"  # the source untouched


def test_a_scanner_named_to_leave_the_dataset_is_rejected_before_anything_is_read(tmp_path):
    root = _dataset(tmp_path / "ds")
    victim = _dataset(tmp_path / "victimT")  # another dataset beside it
    meta = json.loads((root / "dataset.json").read_text())
    for bad in ("../victimT/tgt", str(victim / "tgt")):
        meta["scanners"] = ["ref", bad]
        (root / "dataset.json").write_text(json.dumps(meta))
        with pytest.raises(InputError, match="scanner name") as e:
            load_dataset(root)
        assert "dataset.json" in str(e.value)


def test_a_symlinked_scanner_folder_that_leaves_the_dataset_is_rejected(tmp_path):
    root = _dataset(tmp_path / "ds")
    elsewhere = _dataset(tmp_path / "elsewhere")
    os.rename(root / "tgt", tmp_path / "tgt_moved")
    os.symlink(elsewhere / "tgt", root / "tgt")
    with pytest.raises(InputError, match="leaves its folder"):
        load_dataset(root)


def test_attack_cannot_rewrite_another_folder_through_a_scanner_name(tmp_path, capsys):
    root = _dataset(tmp_path / "ds")
    victim = _dataset(tmp_path / "victimT")
    before = _files(victim)
    meta = json.loads((root / "dataset.json").read_text())
    meta["scanners"] = ["ref", "../victimT/tgt"]
    (root / "dataset.json").write_text(json.dumps(meta))
    assert main(["attack", str(root), "--out", str(tmp_path / "out"), "--attack", "freeze:start=1,end=3"]) == 2
    assert "scanner name" in capsys.readouterr().err
    assert _files(victim) == before and not (tmp_path / "out").exists()


def test_import_scanner_name_cannot_leave_the_output(tmp_path, capsys):
    pcds = tmp_path / "pcds"
    pcds.mkdir()
    write_frame(pcds / f"{10**9}.pcd", make_frame(50, extras=False))
    assert main(["import", str(pcds), "--out", str(tmp_path / "ds"), "--scanner", "../x"]) == 2
    assert "scanner name (--scanner) '../x'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "ds").exists()


@pytest.mark.parametrize("command", ["sync", "detect"])
def test_out_that_is_a_file_or_inside_the_dataset_fails_before_the_run(tmp_path, capsys, command):
    root = _dataset(tmp_path / "ds")
    out_file = tmp_path / "out.txt"
    out_file.write_text("not a folder")
    assert main([command, str(root), "--out", str(out_file), "--quiet"]) == 2
    assert "is a file" in capsys.readouterr().err and out_file.read_text() == "not a folder"
    assert main([command, str(root), "--out", str(root / "out"), "--quiet"]) == 2
    assert "lie inside the source" in capsys.readouterr().err and not (root / "out").exists()


# ---------------------------------------------------------------------------------------- item 4: outputs
def test_an_interrupted_table_write_leaves_the_old_file(tmp_path):
    from lidar_fg.io.tables import write_table

    path = write_table(tmp_path / "t.csv", ("a", "b"), [(1, 2)])

    def rows():
        yield (3, 4)
        raise KeyboardInterrupt  # SIGINT while writing

    with pytest.raises(KeyboardInterrupt):
        write_table(path, ("a", "b"), rows())
    assert path.read_text() == "a,b\n1,2\n"  # not a header-only file
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]  # no temporary left


def test_report_refuses_files_of_another_run(tmp_path):
    from lidar_fg.io.paths import check_same_run, mark_output

    out = tmp_path / "out"
    out.mkdir()
    for name in ("integrity.csv", "sync.csv", "summary.json"):
        (out / name).write_text("x")
    mark_output(out, "detect", files=["integrity.csv", "sync.csv", "summary.json"])
    assert check_same_run(out, ["integrity.csv", "sync.csv"])["command"] == "detect"
    mark_output(out, "sync", files=["sync.csv", "summary.json"])  # `sync` into an old detect folder
    with pytest.raises(InputError, match="integrity.csv was not written by the last run here, `lidar-fg sync`"):
        check_same_run(out, ["integrity.csv", "sync.csv"])
    mark_output(out, "detect", files=(), complete=False)  # a run that died while writing
    with pytest.raises(InputError, match="did not finish"):
        check_same_run(out, ["sync.csv"])


def test_cli_report_refuses_a_folder_mixing_two_runs(tmp_path, capsys):
    from lidar_fg.io.paths import mark_output

    out = tmp_path / "out"
    out.mkdir()
    header = "frame,verdict,p_value,statistic,dof,test,n_suspect_points"
    (out / "integrity.csv").write_text(header + "\n0,clean,0.5,1,1,x,0\n")
    mark_output(out, "sync", files=["sync.csv"])
    assert main(["report", str(out)]) == 2
    assert "integrity.csv was not written by the last run here" in capsys.readouterr().err


def test_a_second_run_into_a_locked_output_is_refused(tmp_path):
    import os
    import subprocess
    import sys

    from lidar_fg.io.paths import LOCK, output_lock

    out = tmp_path / "out"
    with output_lock(out, "sync"):
        assert (out / LOCK).is_file()
        busy = pytest.raises(InputError, match=r"in use by another run: `lidar-fg sync` \(pid")
        with busy, output_lock(out, "detect"):
            pass
    assert not (out / LOCK).exists()
    assert not out.exists()  # nothing was written: no empty folder left
    # a lock whose process is gone is taken over
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    out.mkdir()
    import json
    import socket

    (out / LOCK).write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(), "command": "sync"}))
    with output_lock(out, "sync"):
        assert json.loads((out / LOCK).read_text())["pid"] == os.getpid()

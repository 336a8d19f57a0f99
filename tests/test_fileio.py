"""Writing outputs: renames, symlinks and special files written through, inputs and foreign
folders never overwritten, all-or-nothing transactions, stale temporaries removed."""

import os
import subprocess
import sys
import threading

import pytest

from infra.errors import InputError
from infra.fileio import (
    FOLDER_MARKER,
    TMP_MARK,
    atomic_path,
    json_text,
    locked_dir,
    output_policy,
    output_transaction,
    prepare_output_dir,
    protect_inputs,
    remove_stale_temporaries,
    write_text_atomic,
)


def leftovers(folder):
    return [p.name for p in folder.iterdir() if TMP_MARK in p.name]


def test_a_regular_file_is_replaced_whole(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    write_text_atomic(target, "new")
    assert target.read_text() == "new" and not leftovers(tmp_path)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old" and not leftovers(tmp_path)


def test_a_symlink_is_written_through_and_stays_a_link(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text_atomic(link, '{"a": 1}')
    assert link.is_symlink() and real.read_text() == '{"a": 1}'


def test_a_fifo_is_written_into_not_replaced(tmp_path):
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    received = []
    reader = threading.Thread(target=lambda: received.append(open(fifo).read()))
    reader.start()
    write_text_atomic(fifo, "through the pipe")
    reader.join(timeout=10)
    assert received == ["through the pipe"]
    assert fifo.is_fifo() and not leftovers(tmp_path)


def test_dev_null_stays_a_device(tmp_path):
    write_text_atomic("/dev/null", "nothing")
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


def test_dev_full_is_an_os_error_not_a_replaced_device():
    with pytest.raises(OSError) as info:
        write_text_atomic("/dev/full", "x" * 100_000)
    assert info.value.filename == "/dev/full"
    assert not os.path.isfile("/dev/full")


def test_a_folder_is_refused_as_an_output_file(tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        write_text_atomic(tmp_path, "x")


def test_a_path_under_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        write_text_atomic(tmp_path / "file" / "out.txt", "x")


def test_inputs_are_never_overwritten(tmp_path):
    source = tmp_path / "in.txt"
    source.write_text("precious")
    project = tmp_path / "project"
    project.mkdir()
    with output_policy(force=True):
        protect_inputs(files=[source], dirs=[project])
        with pytest.raises(InputError, match="input of this command"):
            write_text_atomic(source, "x")
        with pytest.raises(InputError, match="inside the input folder"):
            write_text_atomic(project / "new.txt", "x")
        link = tmp_path / "alias.txt"
        link.symlink_to(source)
        with pytest.raises(InputError, match="input of this command"):
            write_text_atomic(link, "x")
    assert source.read_text() == "precious" and list(project.iterdir()) == []


def test_a_transaction_writes_all_or_nothing(tmp_path):
    first, second = tmp_path / "a.txt", tmp_path / "new" / "b.txt"
    with pytest.raises(RuntimeError):
        with output_transaction():
            write_text_atomic(first, "a")
            write_text_atomic(second, "b")
            assert not first.exists()  # nothing in place before the end
            raise RuntimeError("the second output failed")
    assert not first.exists() and not (tmp_path / "new").exists() and not leftovers(tmp_path)
    with output_transaction():
        write_text_atomic(first, "a")
        write_text_atomic(second, "b")
    assert first.read_text() == "a" and second.read_text() == "b"


def test_immediate_writes_land_inside_a_transaction(tmp_path):
    with output_transaction():
        write_text_atomic(tmp_path / "checkpoint", "now", immediate=True)
        assert (tmp_path / "checkpoint").read_text() == "now"


def test_foreign_folders_need_force(tmp_path):
    foreign = tmp_path / "study_area"
    foreign.mkdir()
    (foreign / "insite.pl.t001_01.r004.p2m").write_text("real data")
    with pytest.raises(InputError, match="holds files sinroute did not write"):
        prepare_output_dir(foreign)
    with output_policy(force=True):
        assert prepare_output_dir(foreign) == foreign
    assert (foreign / FOLDER_MARKER).is_file()
    new = prepare_output_dir(tmp_path / "fresh")
    (new / "result.json").write_text("{}")
    assert prepare_output_dir(new) == new  # ours: accepted again


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".out.json.{pid}.abc123{TMP_MARK}.json"
    stale.write_text("half")
    mine = tmp_path / f".other.json.{os.getpid()}.abc123{TMP_MARK}.json"
    mine.write_text("being written")
    assert remove_stale_temporaries(tmp_path) == 1
    assert not stale.exists() and mine.exists()
    write_text_atomic(tmp_path / "out.json", "{}")  # every write sweeps its folder
    assert mine.exists()


def test_a_locked_folder_refuses_a_second_writer(tmp_path):
    code = ("import sys, time; sys.path.insert(0, sys.argv[2]); from infra.fileio import locked_dir\n"
            "with locked_dir(sys.argv[1]):\n    print('locked', flush=True); time.sleep(30)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path), root], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(InputError, match="another sinroute process"):
            with locked_dir(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait()
    with locked_dir(tmp_path):  # free again once the holder is gone
        pass


def test_json_never_holds_nan_or_infinity():
    text = json_text({"a": float("nan"), "b": [float("inf"), 1.5], "c": (1, -float("inf"))})
    assert "NaN" not in text and "Infinity" not in text
    assert text.count("null") == 3

"""Runs sharing an output folder (issue 18): the shards of one job wait for the one making the
embedded world, and a second ``egoloc locate`` into a folder in use is refused, not mixed in."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from egoloc.cli import main as egoloc_main
from egoloc.errors import InputError
from egoloc.utils.io import folder_lock

REPO = Path(__file__).resolve().parents[1]
HOLD = "from egoloc.utils.io import folder_lock; import sys, time\n" + (
    "with folder_lock(sys.argv[1], 'holder'):\n    print('held', flush=True); time.sleep(60)"
)


def _holder(folder: Path) -> subprocess.Popen:
    """A process holding ``folder``'s lock until killed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(folder)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_held_folder_is_refused_and_freed_when_its_holder_is_killed(tmp_path):
    proc = _holder(tmp_path)
    try:
        with (
            pytest.raises(InputError, match=r"holder \(pid \d+\) is"),
            folder_lock(tmp_path, "second", wait=False),
        ):
            pass
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with folder_lock(tmp_path, "second", wait=False):  # no stale lock after a SIGKILL
        assert "second" in (tmp_path / ".egoloc.lock").read_text()


def test_a_second_locate_into_a_folder_in_use_is_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    proc = _holder(out)
    try:
        code = egoloc_main(
            ["locate", "--video", str(tmp_path / "v.mp4"), "--query", str(tmp_path / "p.png"),
             "--out", str(out)]
        )  # fmt: skip
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert str(out) in err[0] and "no other run is writing into" in err[0]
    assert sorted(p.name for p in out.iterdir()) == [".egoloc.lock"]  # nothing else written


def test_locate_called_from_python_holds_its_folder(tmp_path):
    """The lock is ``locate()``'s own, not only the command line's."""
    from egoloc.locate.run import locate

    out = tmp_path / "out"
    proc = _holder(out)
    try:
        with pytest.raises(InputError, match="no other run is writing into"):
            locate(tmp_path / "v.mp4", tmp_path / "p.png", out)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert sorted(p.name for p in out.iterdir()) == [".egoloc.lock"]


def test_shards_started_together_make_the_embedded_world_once(tmp_path, monkeypatch):
    """Two shards of one job reach the world at once: one makes it, the other waits and
    reuses it (they used to make it both, the second swapping the folder under the first)."""
    spec = importlib.util.spec_from_file_location("infer_for_locks", REPO / "infer.py")
    infer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(infer)
    import egoloc.data.synthetic.export as export

    made = []

    def slow_world(folder, seed, settings):
        made.append(folder)
        time.sleep(0.5)  # the other shard arrives meanwhile
        folder.mkdir(parents=True)
        (folder / "manifest.json").write_text("{}")

    monkeypatch.setattr(export, "generate_world", slow_world)
    found = []
    shards = [
        threading.Thread(target=lambda: found.append(infer.default_world(tmp_path, 0)))
        for _ in range(2)
    ]
    for t in shards:
        t.start()
    for t in shards:
        t.join()
    assert made == [tmp_path / "world"] and found == [tmp_path / "world"] * 2


def test_a_refused_locate_leaves_no_folder_behind(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["locate", "--video", tmp_path / "v.mp4", "--query", tmp_path / "p.png", "--out", out]
    assert egoloc_main([str(a) for a in argv]) == 2
    assert "does not exist" in capsys.readouterr().err and not out.exists()

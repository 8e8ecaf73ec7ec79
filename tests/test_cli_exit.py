"""The command line's fast exit: the status, atexit handlers and buffered output survive skipping the interpreter's
teardown, and a live non-daemon thread gets the ordinary exit instead."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from vslam.cli import exit_fast

_SCRIPT = """
import atexit, sys
from vslam.cli import exit_fast
atexit.register(lambda: print("atexit ran", flush=True))
sys.stdout.write("buffered " * 2000)  # more than one buffer, not flushed by hand
sys.stderr.write("err line")
exit_fast(3)
"""


def test_exit_fast_keeps_status_output_and_atexit_handlers():
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3
    assert r.stdout.count("buffered") == 2000 and r.stdout.endswith("atexit ran\n")
    assert r.stderr == "err line"


def test_exit_fast_waits_for_a_live_thread_through_sys_exit():
    release = threading.Event()
    t = threading.Thread(target=release.wait)
    t.start()
    try:
        with pytest.raises(SystemExit) as info:  # the ordinary exit, which joins the thread
            exit_fast(5)
        assert info.value.code == 5
    finally:
        release.set()
        t.join()


def test_python_m_vslam_exits_with_the_commands_status(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vslam", "info", str(tmp_path / "missing")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "vslam: error:" in r.stderr

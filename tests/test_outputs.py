"""The run's streamed writers: frames.csv round trip and the array-memory count."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.outputs import FrameLog, array_bytes, read_frame_log


def test_frame_log_round_trip(tmp_path):
    log = FrameLog(tmp_path)
    log.append(0, 0.0, "init", True, 1, 0, 0, 12.5, 3.25)
    log.append(1, 0.1, "lost", False, 1, 40, 7, 20.0, 0.0)
    log.close()
    cols = read_frame_log(tmp_path / "frames.csv")
    np.testing.assert_array_equal(cols["frame"], [0, 1])
    np.testing.assert_array_equal(cols["keyframe"], [1, 0])
    np.testing.assert_allclose(cols["frame_ms"], [12.5, 20.0])
    np.testing.assert_allclose(cols["loop_ms"], [3.25, 0.0])
    assert list(cols["status"]) == ["init", "lost"]
    assert np.all(cols["rss_mb"] > 0)


@dataclass
class _Holder:
    a: np.ndarray
    items: list


def test_array_bytes_counts_every_reachable_array_once():
    a = np.zeros(100)  # 800 bytes
    b = np.zeros((10, 32), np.uint8)  # 320 bytes
    inner = _Holder(b, [a])
    outer = _Holder(a, [inner, {"x": b}, (a,)])
    assert array_bytes(outer) == 800 + 320
    assert array_bytes(inner, outer) == 1120
    assert array_bytes(_Holder(np.zeros(0), [])) == 0

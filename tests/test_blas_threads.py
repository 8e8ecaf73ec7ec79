"""The thread variables set before numpy and OpenCV load."""

from __future__ import annotations

from vslam.blas_threads import single_threaded_blas


def test_one_thread_for_blas_and_opencv_unless_the_user_chose():
    env = {"OMP_NUM_THREADS": "3"}
    single_threaded_blas(env)
    assert env["OPENBLAS_NUM_THREADS"] == "1" and env["OPENCV_FOR_THREADS_NUM"] == "1"
    assert env["OMP_NUM_THREADS"] == "3"
    single_threaded_blas(env, override=True)
    assert env["OMP_NUM_THREADS"] == "1"

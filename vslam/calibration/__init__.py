"""Stereo rig calibration: board detection, per-camera and stereo calibration, rectification, calib files, reports."""

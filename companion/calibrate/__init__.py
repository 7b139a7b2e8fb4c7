"""Calibration of the sensor: camera intrinsics and the laser rays (`companion calibrate`).

Modules: frames (input, sharpness, progress), intrinsics (chessboard / ChArUco, Zhang's
method), laser_rays (Caccia eqs. 1 and 8 by least squares), reference (the rangefinder
matched to a recording in time), report (TOML, residuals, PNG), commands (the CLI).
"""

"""groundmap.eval: scores against ground truth. It sits above the stages (it may import them; no stage imports it).

- :mod:`~groundmap.eval.trajectory`: KITTI-style relative errors and the absolute trajectory error;
- :mod:`~groundmap.eval.disparity`: disparity error statistics (Middlebury conventions);
- :mod:`~groundmap.eval.changes`: change detections against the true change points;
- :mod:`~groundmap.eval.calibration`: a calibrated rig against the true one;
- :mod:`~groundmap.eval.layers`: layer metrics beyond per-cell differences (the manhole edge);
- :mod:`~groundmap.eval.score_run`: every metric of a run's outputs against a simulated recording (``groundmap eval``).
"""

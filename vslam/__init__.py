"""vslam: stereo visual graph-SLAM (front-end, pose-graph back-end, evaluator)."""

__version__ = "0.1.0"

"""Filter: EKF-SLAM over one joint Gaussian, the classical estimator the graph replaced, beside `backend/`.

Owns: the SE(3) camera pose (error state on the tangent space, [rotation, translation], right perturbation
`T ⊞ d = T Exp(d)`, the helpers of `vslam.geometry`), optionally its constant velocity, and up to K 3-D point
landmarks, with their full covariance; prediction (constant velocity, or a frame-to-frame odometry step as the
control), Joseph-form stereo updates with a Mahalanobis gate, landmark initialisation from stereo and
marginalisation of landmarks out of view for long (`ekf_slam.EkfSlam`); NEES / NIS (`consistency`); synthetic
worlds with known noise (`synthetic`); the 2-D teaching filter (`ekf2d`: x, y, theta, range-bearing).
May import: numpy, scipy, `vslam.geometry` (and, lazily, matplotlib and Pillow for the teaching pictures).
Must not know about images, features or the pipeline.
The one object that crosses into it: `StereoObservations` (per frame: map-point ids, rectified (u_l, v, u_r)
pixels and their 1-sigma noise), built by the composition layer (`vslam/ekf_pipeline.py`) from the front-end.
"""

from vslam.lazy_exports import lazy_exports

# Loaded on first use (vslam/lazy_exports.py): importing one submodule does not load the others.
__getattr__, __dir__ = lazy_exports(__name__, {
    "vslam.filter.consistency": ("chi2_bounds", "nees"),
    "vslam.filter.ekf_slam": ("EkfSlam", "FrameUpdate"),
    "vslam.filter.params": ("FilterParams",),
    "vslam.filter.stereo_model": ("StereoObservations",),
})

__all__ = ["EkfSlam", "FrameUpdate", "FilterParams", "StereoObservations", "chi2_bounds", "nees"]

"""Typed parameters of the stereo front-end (pixels, metres, degrees as named); defaults tuned on KITTI."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class FeatureParams:
    """ORB extraction with grid bucketing."""

    n_features: int = 2000  # kept per image after bucketing
    pool_factor: float = 2.0  # ORB detects pool_factor * n_features candidates before bucketing
    scale_factor: float = 1.2
    n_levels: int = 7  # (8, ORB-SLAM's: APE raw 0001 / S2 / sample 0.0500 / 0.4498 / 0.0352 m; 7: 0.0478 / 0.4296 /
    # 0.0341; 6: 0.0470 / 0.4359 / 0.0379. The coarsest level's corners are localised worst (sigma x 3.6), and
    # keyframes at every frame need little scale range; EuRoC static unchanged, speed unchanged)
    fast_threshold: int = 20  # strong corners, preferred in every cell
    fast_threshold_low: int = 14  # accepted only where a cell has too few strong corners
    # (14 instead of 7: ORB detection ~5 ms/image cheaper; APE raw 0001 0.059 -> 0.060 m, S2 0.825 -> 0.813 m,
    # sample 0.054 -> 0.055 m, EuRoC static max displacement 2.0 -> 2.1 mm)
    cell_size: int = 48  # grid cell edge in pixels (level-0)
    edge_threshold: int = 19
    patch_size: int = 31


@dataclass
class StereoParams:
    """Stereo matching of the rectified left and right images (row-band descriptors or coarse block matching),
    sub-pixel disparity."""

    method: str = "block"  # 'block': no right-image features, a cv2.StereoBM candidate on a coarse pyramid level
    # (block_*) refined at level 0 as descriptor matches are; 'descriptor': right-image ORB matched along the row
    # band (with map.keyframe_close_tracked / _untracked 100 / 70, its defaults until session 12). Session 12
    # (issues 11, 13), 4-seed suite means with the keyframe rule below: 0.0871 -> 0.0845 m, worst row s2/every3
    # 14.78 -> s2/first-half 14.06 mm/m; raw 0001 every 3rd 0.1071 -> 0.0588 m, S2 0.4421 -> 0.4225 m, raw 0001
    # 0.0492 -> 0.0558 m, the sample 0.0343 -> 0.0378 m; the right image's ORB and matching (18.7 ms CPU a frame
    # on raw 0001) become 7.0 ms. Block matching alone: seed-0 suite 0.0872 -> 0.0928 m (README)
    block_level: int = 2  # block matching on the image reduced by cv2.pyrDown this many times (2: a quarter)
    block_max_disparity_px: float = 128.0  # level-0 px searched by block matching (KITTI: depths from 3 m; the
    # sample's rig from 1.6 m; nearer scenes: raise it, the block matching's time grows with it)
    block_size: int = 9  # cv2.StereoBM's odd block edge, coarse pixels
    block_uniqueness: int = 10  # cv2.StereoBM's uniqueness ratio, percent
    block_texture: int = 10  # cv2.StereoBM's texture threshold
    block_refine_search: int = 6  # +- level-0 px of the SAD refinement around a block-matching candidate
    block_distinct_ratio: float = 0.0  # > 0: best SAD <= this x the lowest 2+ px away (0: off). On raw 0001 against
    # SGBM, matches above 0.8 are off by > 3 px 4-14 times as often as those below, yet 0.8 made the seed-0 suite
    # worse with method 'block' (0.0928 -> 0.1073 m: raw paths read long; README, "Stereo without right features")

    row_tolerance: float = 2.0  # +-rows (times the octave scale) a right candidate may sit from the left row
    min_depth: float = 0.3  # metres; gives the largest disparity searched
    max_disparity_px: float = 0.0  # 0 -> fx * b / min_depth
    min_disparity_px: float = 0.25  # smaller disparities are treated as "no depth"
    max_hamming: int = 75
    ratio: float = 0.85  # best / second-best Hamming distance among the row band (uniqueness)
    max_octave_gap: int = 1
    subpixel_half_window: int = 5  # SAD patch is (2w+1)^2 at level 0
    subpixel_search: int = 4  # +- pixels around the descriptor match
    far_baselines: float = 40.0  # points beyond far_baselines * b are flagged far (rotation only)
    disparity_sigma_px: float = 0.35  # 1-sigma disparity noise at level 0 (grows with the octave scale)
    edge_check_px: float = 0.0  # > 0: a stereo match is dropped when the left and right halves of its SAD patch,
    # matched alone, disagree by more than this (px): the patch straddles an occluding edge and reads the
    # foreground's disparity for a background point (issue 11, session 12; stereo_matching.straddles_depth_edge).
    # Renders: new far points at an edge read +0.28 px (< 5 px) / +0.08 px (5-10 px); on raw 0001 the check drops
    # real matches (0.5: inliers 904 -> 724 a frame) and the far points read shorter; suite: see README; off
    far_by_point_depth: bool = False  # a tracked or adjusted observation is far (no disparity in tracking, a
    # ba_far_disparity_factor wider one in the BA) by its map point's depth in that camera, not by its measured
    # disparity: the measured rule keeps a disparity near the threshold only when its noise read it large (a
    # selection on the measurement, +0.11 px at 19-25 m with 0.5 px noise; issue 11, session 12). It does not
    # reach the step (tests/test_tracking_far_selection.py); suite seed 0: 0.0872 -> 0.0891 m, worst row 14.73 ->
    # 14.86 mm/m, every 2nd / 3rd frame +19.5 / +20.4 %; off
    disparity_per_level_px: float = 0.0  # added to a feature's disparity per ORB level it was detected at (issue 11,
    # session 11: raw 0001's disparities read -0.05 px per level against its own poses, the renders' 0; off: it
    # shortens raw 0001's path against its ground truth, see README)


@dataclass
class TrackingParams:
    """Projection-guided matching of map points into a new left image."""

    search_radius: float = 12.0  # pixels at level 0 (times the octave scale) around the predicted projection
    wide_radius: float = 40.0  # used when the narrow search finds too few matches
    max_hamming: int = 80
    ratio: float = 0.85
    orientation_bins: int = 30
    orientation_keep: int = 3  # keep matches in the 3 most common rotation bins (ORB-SLAM's check)
    min_matches_narrow: int = 60  # below this the wide search runs
    min_matches_wide: int = 30  # below this brute-force matching against the local map runs
    second_pass_radius: float = 0.0  # (4 px in ORB-SLAM) re-search the local map around projections from the
    # refined pose; 0 = off
    worker_threads: bool = True  # extract ORB and match the stereo pair in worker threads, one frame ahead (False:
    # everything in the calling thread, the same results; for batches that run one job per core)
    extraction_nice: int = 5  # OS priority increment of the two extraction workers (Linux, per thread): they
    # extract the next pair, so the frame being tracked and mapped goes first; 0 = as the calling thread. (Session 8,
    # bench_frontend --vslam-only on raw 0001, quiet machine, 6 interleaved pairs: 5 was faster in all 6, median
    # ms/frame 31.8 / 35.9 / 39.1 / 42.4 / 35.1 / 42.7 against 40.2 / 40.9 / 47.0 / 44.1 / 44.1 / 48.6 with 0; 10
    # no faster than 0; the poses are the same)
    descriptor_fallback: bool = True  # when the projection matches give no pose, match the local map by descriptor
    # alone and estimate again (suite 0.1271 -> 0.0909 m: S2 every 2nd / 3rd frame 10.98 / 12.36 -> 0.54 / 1.02 m,
    # S2 second half 0.98 -> 0.21 m; every other row unchanged)
    fallback_below_inliers: int = 100  # also try the descriptor fallback when the projection matches' pose has
    # fewer inliers than this (the estimate with more inliers is kept); 0: only when they give no pose. (Session 8:
    # S2 every 2nd frame had 24-60 inliers on frames 5-12 after a turn and its path came out 11 % short, 5.67 m
    # APE, with map.point_depth_debias 2; with 100: 0.53 m. Suite with the debias 0.0989 -> 0.0882 m; without it
    # 0.0887 -> 0.0885 m, worst row 15.09 -> 15.08 mm/m, only S2 every 2nd / 3rd / second half change, -4.0 / -0.1 /
    # -0.2 %; it runs on few frames of other clips)
    research_after_miss: bool = True  # when the motion model was off (the first frames, a turn, frames dropped),
    # search the local map again within search_radius of the projections from the estimated pose and refine once
    # more (the near points the wrong prediction missed) ... (session 7, with covisibility.earlier_pass: suite
    # 0.0908 -> 0.0885 m, worst row s2/every3 15.20 -> 15.10 mm/m; raw 0001 every 2nd / 3rd frame -6.6 / -3.8 %,
    # seeds -6..-12 %, S2 +3.4 %; the 10-lap raw 0001 run stays healthy, APE 0.0459 m, no keyframe after lap 1.
    # Session 6 had measured it off: the 10-lap run broke, the chain earlier_pass mends)
    research_shift_px: float = 6.0  # ... i.e. when the estimate moved the projections of the local map by more
    # than this (90th percentile, level-0 px) from the predicted ones, or the narrow search had failed
    restart_jump_m: float = 3.0  # a frame the descriptor fallback found restarts the motion model from rest only
    # when its pose lies farther than this from the prediction (or turned more than restart_jump_deg): a jump back
    # to a mapped place, not a velocity. Until session 12 every such frame restarted it, and a clip whose first
    # frames need the fallback (S2 with block stereo: 1 m a frame) was then predicted from rest on every frame and
    # matched by descriptor alone; in seeds 1-3 one such frame went 1 m wrong (S2 APE Sim(3) 0.05 -> 0.35 m)
    restart_jump_deg: float = 10.0


@dataclass
class MotionParams:
    """PnP RANSAC and the robust motion-only refinement of the stereo reprojection error."""

    ransac_reproj_px: float = 2.5
    ransac_iterations: int = 200
    ransac_confidence: float = 0.999
    min_inliers: int = 20  # fewer -> the frame is reported as lost and the motion model is used
    pixel_sigma: float = 1.0  # 1-sigma keypoint noise at level 0 (grows with the octave scale)
    huber_stereo: float = 2.796  # sqrt(7.815): chi2(3) 95 %
    huber_mono: float = 2.448  # sqrt(5.991): chi2(2) 95 %
    refine_rounds: int = 4  # outlier re-classification rounds (ORB-SLAM's scheme)
    refine_iterations: int = 5  # Gauss-Newton iterations per round (converges within 5 on KITTI)
    converged_step: float = 1e-5  # a round ends after a step smaller than this (rad / m; 1e-7 took ~40 % more
    # iterations for changes below 1e-9)


@dataclass
class MapParams:
    """Keyframes, map points and the local map."""

    local_keyframes: int = 10  # local map = points seen by the N keyframes covisible with the last frame
    reuse_map: bool = True  # keep every live map point and choose the local map by covisibility, so a revisited
    # place is tracked against its old points (False: the local map is the points seen by the last N keyframes
    # and older points are dropped)
    redundant_translation: float = 1.5  # m: no keyframe where a covisible keyframe of an earlier pass lies this
    # close (session 12: 1.0 when every KITTI frame was a keyframe, ~1 m apart; block stereo puts raw 0001's 1.5 m
    # apart, and with 1.0 the 10-lap run added 433 keyframes after lap 1 and grew 256 -> 401 MB; with 1.5 none and
    # 253 -> 256 MB; the 4-seed suite is identical to the digit in all 21 rows)
    redundant_rotation_deg: float = 5.0  # ... close and turned less than this (map reuse: keyframes grow with area)
    revisit_keyframe_rule: bool = False  # on a revisit, judge the keyframe rule (tracked share, motion) against
    # the nearest covisible keyframe of the earlier pass instead of the newest keyframe
    covisibility_edge_min_points: int = 50  # a keyframe that tracked this many points of a keyframe of an earlier
    # pass (older than local_keyframes) gets a pose-graph edge to it (0: none), keeping revisits tied to the old map
    keyframe_tracked_ratio: float = 0.75  # new keyframe when tracked < ratio * well-observed points of the reference
    keyframe_max_frames: int = 10  # ... or after this many frames
    keyframe_min_tracked: int = 50  # ... or when fewer map points are tracked
    keyframe_close_tracked: int = 160  # ... or fewer close points tracked than this
    keyframe_close_untracked: int = 110  # ...   while more close points than this could be added (ORB-SLAM's 100 /
    # 70 scaled by 1.6, the stereo depths the block matcher gives against the descriptor matcher: 1.54x on renders,
    # 1.97x on raw 0001; the only scale tried. With 100 / 70 block matching adds keyframes on 43 of raw 0001's 108
    # frames, not 105, and the seed-0 suite reads 0.0928 m; with 160 / 110 on 69, and 0.0829 m)
    keyframe_translation: float = 3.0  # ... or moved more than this (m) since the reference keyframe
    keyframe_rotation_deg: float = 10.0  # ... or turned more than this
    max_new_points: int = 1500  # new map points per keyframe (closest first)
    cull_min_found_ratio: float = 0.25  # cull points found in < 25 % of the frames they should have been seen in
    cull_after_keyframes: int = 2  # ... checked once the point is this many keyframes old
    fuse_observations: bool = True  # refine a map point's position from repeated stereo observations
    point_depth_debias: float = 2.0  # k: a point made (or fused) from one stereo view takes the disparity
    # d + k sigma^2 / d (sigma = disparity_sigma_px, x octave scale with point_depth_debias_octave); fx b / d is a depth
    # biased far by sigma^2 / d^2 (k = 1 removes it for the model's sigma; 2: real disparities are noisier). At
    # 3 m steps far points are seen by few keyframes and carry the bias into the scale (session 8, suite 0.0885 ->
    # 0.0879 m, worst row s2/every3 15.09 -> 14.93 mm/m; raw 0001 every 3rd -12.1 %, S2 -4.4 %, S2 every 2nd -4.0 %,
    # raw 0001 gain x0.6 +5.9 %, first / second half +3.9 / +3.3 %, seed 2 +8.0 %; 4: suite 0.0887 m, not kept; 0: off)
    point_depth_debias_measured: bool = False  # sigma of the debias measured online from the windowed BA's
    # disparity residuals (mapping/disparity_noise.py; constant over octaves, as measured: 0.2-0.3 px on raw 0001
    # and S2, 0.07-0.11 px on the renders) instead of the model's disparity_sigma_px x octave scale. Session 9,
    # suite 0.08818 m / worst 14.80 mm/m with the defaults: with k = 1 0.08855 / 14.85; with k = 1 and
    # ba_point_debias 1 0.08824 / 14.89 (README, "Is the depth debias principled?"); off
    point_depth_debias_octave: bool = False  # the debias's model sigma grows with the octave scale (False: the
    # model's disparity_sigma_px at every octave, as the stereo covariance and the windowed BA take it, and as the
    # BA's residuals measure it: the disparity is refined on a level-0 patch whatever the octave). Session 10 suite
    # (21 rows), with fuse_at_prior_depth and ba_point_debias 2 (the defaults since): 0.08818 -> 0.08721 m, worst row
    # s2/every3 14.80 -> 14.73 mm/m (README, "Why the scale grows with the frame step"); alone 0.08724 m but worst
    # row 14.82 mm/m (neutral perturbations move that row +-0.7 %), not kept by the rule
    fuse_at_prior_depth: bool = True  # a fused stereo view's covariance is propagated at the point's current
    # depth (so the views of one point weigh alike) instead of at its own noisy disparity (a weight growing with d^4
    # biases the fused depth near by about 2 sigma^2 / d^2, twice the far bias the debias removes). Session 9 suite:
    # 0.08818 -> 0.08770 m but worst row s2/every3 14.80 -> 14.98 mm/m; with ba_point_debias 2: 0.08675 m, worst row
    # 14.89 mm/m (+0.6 %): not kept. Session 10, with point_depth_debias_octave off too: 0.08721 m, 14.73: kept
    ba_point_debias: float = 2.0  # k': after each windowed BA, move its points towards the newest keyframe by
    # k' var_r / r (var_r: the BA's point covariance along the ray, scaled to the measured noise when
    # point_depth_debias_measured), the bias of the MLE depth of a point seen by several stereo views; 0: off.
    # Session 10 suite with the two above: k' = 2 0.08721 m / 14.73 mm/m, k' = 1 0.08765 m / 14.74 mm/m
    depth_posterior: bool = False  # place points at the posterior mean of their disparity among the disparities
    # the keyframe measures (Tweedie's formula; mapping/disparity_prior.py): a new point takes d + k sigma^2 / d with
    # each point's k = g - 1 from the slope g of the keyframe's log-disparity density, instead of
    # point_depth_debias's constant k; fused views enter raw (the creation's shift then shrinks as 1 / views, as
    # the posterior's does); the windowed BA's points move by -k var_r / r with k read from the newest keyframe's
    # disparities, instead of ba_point_debias's; sigma is the measured disparity noise (mapping/disparity_noise.py).
    # Renders at their own noise: points at 43-86 m -0.19 % at the end (defaults: -1.54 %); raw 0001 every 3rd
    # frame: the far points' step -1.11 -> -0.08 %, but the mid-range points' disparities read short on real images
    # and every real path gets longer: suite, mean over seeds 0-3, 0.0871 -> 0.0890 m, worst row s2/every3 14.78 ->
    # 15.20 mm/m, S2 +5.0 %, raw 0001 every 3rd +11.1 % (README, "Why the map places far points too near"); off
    depth_posterior_bandwidth: float = 0.25  # kernel width of that density estimate, in log disparity (over the
    # newest ba_keyframes keyframes' disparities, ~3600 on KITTI; 0.1 over one keyframe's ~900 left k +-4 noisy)
    ba_keyframes: int = 4  # windowed bundle adjustment over the newest N keyframes at each keyframe; 0 = off
    # (4 instead of 5: BA median 37-41 -> 28-30 ms/frame in bench_frontend on KITTI raw 0001, APE 0.0645 -> 0.068 m,
    # S2 0.688 -> 0.694 m, sample 0.052 -> 0.053 m; 3 is ~16 ms but S2 0.739 m, raw 0.074 m. Fewer keyframes cost
    # more accuracy: KITTI has only ~300 stereo points nearer than 40 baselines per frame, so the close-point rule
    # fires on every frame; switching it off or waiting 2 frames between keyframes gives S2 0.89-1.3 m.)
    ba_iterations: int = 5  # Levenberg-Marquardt iterations per outlier round (2 rounds)
    ba_min_gain: float = 0.02  # a round stops once an accepted step lowers the cost by less than this fraction
    # (1 % gave the accuracy of 0.1 % on KITTI raw 0001 and S2 with about a third fewer iterations; with far
    # disparities in the BA, 2 % gives APE raw 0.0500 / S2 0.4498 / sample 0.0352 m against 0.0498 / 0.4514 /
    # 0.0352 at 1 %, with 4.4 instead of 4.95 linearisations, BA 8.6 -> 7.3 ms; 5 %: 0.0504 / 0.4556 m, 6.2 ms)
    ba_async: bool = True  # run the bundle adjustment in a local-mapping thread, applied one frame later
    ba_process: bool = True  # ... solved in a child process: no interpreter lock shared with tracking
    # (bench_frontend on KITTI raw 0001: 39.5 -> 36.3 ms per frame with ba_nice 10; APE of all three clips unchanged)
    ba_nice: int = 10  # OS priority increment of that process, so it takes the cores' idle time first
    ba_every: int = 1  # run the bundle adjustment on every n-th keyframe
    ba_fixed_keyframes: int = 2  # older keyframes observing the window's points, held fixed with their observations
    # (the most such points first; ORB-SLAM's fixed keyframes): the window is tied to the map it revisits. Suite
    # (21 rows), geometric mean of APE SE(3): 0 -> 0.1298 m, 2 -> 0.1271 (raw 0001 every 3rd frame 0.135 -> 0.119,
    # reversed -11 %, gain x1.4 -12 %, seeds 2-3 -11 %; S2 +2.6 %, sample 0.0333 -> 0.0345 m), 4 -> 0.1271 (S2 +8 %);
    # the 10-lap raw 0001 run: APE 0.048 -> 0.046 m, keyframes 106 + 6 both. (With the exact ORB level positions too,
    # the suite gave 0.1244 but the 10-lap run broke: 104 keyframes added in lap 6, APE 1.67 m.)
    ba_max_points: int = 100000  # cap on the points adjusted (those seen by most window keyframes first)
    ba_far_disparity_factor: float = 4.0  # far points' disparities enter the BA with this times the disparity
    # sigma; 0 = not at all (rotation only, as in tracking). Measured APE raw 0001 / S2 / sample (m), with 8 ORB
    # levels and a 1 % BA gain: 0 -> 0.063 / 0.401 / 0.038; 2 -> 0.049 / 0.477 / 0.033; 4 -> 0.050 / 0.451 / 0.035;
    # 8 -> 0.055 / 0.429 / 0.040; with the defaults here: 0 -> 0.061 / 0.394 / 0.038; 2 -> 0.049 / 0.462 / 0.032;
    # 4 -> 0.048 / 0.430 / 0.034. Far disparities pin the far points' depths (BA ~1 ms cheaper, fewer iterations),
    # but S2's residual disparity bias (its offset is not constant along the clip) then reaches the scale.


@dataclass
class DisparityOffsetParams:
    """Estimation of a constant disparity offset delta (px, added to every measured disparity) and its gates."""

    enabled: bool = True  # correct disparities by the current delta (the initial one, then the estimates)
    initial_px: float = 0.0  # known offset (e.g. a previous run's estimate), applied from the first frame
    initial_sigma_px: float = 0.0  # > 0: initial_px is a prior with this 1-sigma for the estimation; 0: none
    estimate: bool = True  # self-calibrate delta from the keyframes
    window_keyframes: int = 16  # most keyframes in one estimation window (its oldest pose is held fixed)
    min_keyframes: int = 4  # fewest keyframes in a window
    min_translation_baselines: float = 16.0  # a window is solved once its keyframes span this many baselines
    min_disparity_px: float = 1.0  # observations with a smaller (corrected) disparity are left out (z > fx b)
    min_points: int = 150  # points seen by >= 2 window keyframes with a disparity
    min_disparity_ratio: float = 1.5  # depth spread: 90th / 10th percentile of the points' disparities
    sigma_inflation: float = 2.75  # the Hessian's sigma times this: consecutive independent windows on KITTI raw
    # 0001 scatter 2.75x (S2: 4.7x) more than their Hessian sigmas say (correlated matching errors, model misfit)
    max_sigma_px: float = 0.15  # adopt an estimate only when its (inflated) standard deviation is below this
    min_offset_px: float = 0.25  # ... and |delta| at least this: the estimator's own error on perfectly calibrated
    # rigs (windows: up to +0.17 px on the synthetic sample, +0.09 px on KITTI raw 0001) must not change a good rig,
    # where a 0.06 px change already costs 0.2 % of scale (raw 0001 APE 0.059 -> 0.096 m)
    min_significance: float = 3.0  # ... and |delta| at least this many sigmas
    converged_sigma_px: float = 0.04  # stop re-estimating once the fused standard deviation is below this
    max_windows: int = 4  # most windows solved (the first adoption and its refinements)
    iterations: int = 8  # Levenberg-Marquardt iterations per outlier round (S2: 8x2 = 15x3 to 3e-4 px, 100 ms)
    rounds: int = 2  # outlier re-classification rounds
    # The offset's term across the image, d' = d + delta + per_u (u - cx) (issue 11, session 11: raw 0001 reads
    # -0.57e-3 px per px from its own poses, -0.62e-3 from the ground truth's; S2 and the sample see README).
    initial_per_u: float = 0.0  # known column term (px per px of u - cx), applied from the first frame
    estimate_per_u: bool = False  # measure it in every window (pixels triangulated at the window's solved poses,
    # disparity error fitted as a + b d + per_u (u - cx) + g (v - cy)); adopted under the offset's gates, its
    # largest correction across the image (|per_u| width / 2) against min_offset_px


@dataclass
class FrontendParams:
    """All front-end parameters and the random seed (RANSAC)."""

    features: FeatureParams = field(default_factory=FeatureParams)
    stereo: StereoParams = field(default_factory=StereoParams)
    tracking: TrackingParams = field(default_factory=TrackingParams)
    motion: MotionParams = field(default_factory=MotionParams)
    map: MapParams = field(default_factory=MapParams)
    disparity_offset: DisparityOffsetParams = field(default_factory=DisparityOffsetParams)
    seed: int = 0

"""The ``backend:`` section of ``configs/slam.yaml``: wheel kinematics and batch optimization.

Other stages keep their own sections in the same file; this module validates only ``backend``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from mmwave_slam.configs import SLAM_CONFIG, load_section
from mmwave_slam.configs.robot import Strict

DEFAULT_SLAM_CONFIG = SLAM_CONFIG

Integrator = Literal["euler", "rk2", "exact"]
Hold = Literal["zoh", "mean"]
Method = Literal["lm", "gn", "dogleg"]
Init = Literal["file", "chordal", "spanning_tree"]


class WheelCalibrationConfig(Strict):
    """Online wheel-odometry calibration (backend/calibration.py): scales of the wheel translation
    and yaw increments estimated from well-constrained ICP steps, applied once confident."""

    enabled: bool = Field(True, description="estimate and apply the scales")
    estimate_yaw: bool = Field(True, description="also estimate the yaw scale (effective wheel base)")
    prior_scale: float = Field(1.0, gt=0, description="translation scale before any data")
    prior_sigma: float = Field(0.05, gt=0, description="1-sigma of the translation scale prior")
    yaw_prior_scale: float = Field(1.0, gt=0, description="yaw scale before any data")
    yaw_prior_sigma: float = Field(0.05, gt=0, description="1-sigma of the yaw scale prior")
    icp_translation: bool = Field(False, description="ICP steps measure the translation scale")
    icp_yaw: bool = Field(True, description="ICP steps measure the yaw scale")
    doppler_translation: bool = Field(True, description="Doppler forward speeds measure the translation scale")
    doppler_yaw: bool = Field(False, description="Doppler yaw rates measure the yaw scale")
    doppler_speed_only: bool = Field(True, description="when the joint (v, w) Doppler solve is refused, solve v alone "
                                     "with w held at the wheel yaw rate (one radar, short lever arm)")
    min_variance_factor: float = Field(0.01, gt=0, description="floor of the a posteriori variance factor")
    min_translation: float = Field(0.02, ge=0, description="m of wheel travel an ICP step needs to be used")
    min_rotation: float = Field(0.02, ge=0, description="rad of wheel yaw an ICP step needs for the yaw scale")
    max_icp_forward_sigma: float = Field(0.03, gt=0, description="m; ICP steps less constrained along the motion are unused")
    max_icp_yaw_sigma: float = Field(0.1, gt=0, description="rad; ICP steps with a larger yaw sigma give no yaw sample")
    icp_sigma_floor: tuple[float, float, float] = Field((0.005, 0.005, 0.002), description="m, m, rad added to the ICP covariance")
    min_speed: float = Field(0.1, ge=0, description="m/s of wheel speed a Doppler sample needs")
    min_yaw_rate: float = Field(0.2, ge=0, description="rad/s of wheel yaw rate a Doppler yaw sample needs")
    doppler_elevation_sigma: float = Field(0.05, ge=0, description="rad; elevation noise of the radars, "
                                           "for the elevation-window bias of the Doppler speed (0: not modelled)")
    doppler_sigma_floor: tuple[float, float] = Field((0.01, 0.02), description="m/s, rad/s added to the Doppler covariance")
    gate_chi2_2dof: float = Field(9.21, gt=0, description="Mahalanobis^2 gate of an ICP translation residual (2 dof)")
    gate_chi2_1dof: float = Field(6.63, gt=0, description="Mahalanobis^2 gate of a yaw or Doppler speed residual (1 dof)")
    confident_sigma: float = Field(0.003, gt=0, description="the translation scale is applied once its 1-sigma is below this")
    yaw_confident_sigma: float = Field(0.006, gt=0, description="the yaw scale is applied once its 1-sigma is below this")
    min_samples: int = Field(30, ge=1, description="accepted steps needed before a scale is applied")
    max_deviation: float = Field(0.2, gt=0, lt=1, description="|scale - 1| above this is never applied")


class KinematicsConfig(Strict):
    """Wheel odometry: integrator, hold rule between messages, wheel-rate noise, online calibration."""

    integrator: Integrator = "exact"
    hold: Hold = "zoh"
    max_hold: float = Field(0.1, ge=0, description="s a query may extrapolate past the last message")
    wheel_rate_noise_density: float = Field(0.01, ge=0, description="rad/s/sqrt(Hz) per wheel")
    wheel_slip_variance: float = Field(0.0025, ge=0, description="rad^2 per rad of wheel travel")
    # 16384 messages = 5.5 min of the 50 Hz encoder stream in Python lists (the frame path queries the last
    # second); older ones go to a scratch file, 48 B each (docs/performance.md "Bounding the pipeline's records")
    history_in_memory: int = Field(16384, ge=1, description="wheel messages kept in RAM (up to twice this); "
                                   "older ones are read back from a scratch file")
    calibration: WheelCalibrationConfig = WheelCalibrationConfig()


class OptimizeConfig(Strict):
    """Batch pose-graph optimization (gtsam)."""

    method: Method = "lm"
    init: Init = "file"
    max_iterations: int = Field(200, gt=0)
    relative_error_tol: float = Field(1e-10, ge=0)
    absolute_error_tol: float = Field(1e-10, ge=0)
    anchor_sigmas: tuple[float, float, float] = Field((1e-6, 1e-6, 1e-8), description="m, m, rad")


class KeyframeConfig(Strict):
    """A keyframe scan enters the graph when the robot moved, turned or waited enough since the last."""

    min_distance: float = Field(0.2, ge=0, description="m travelled (wheel odometry)")
    min_rotation: float = Field(0.2, ge=0, description="rad turned")
    max_interval: float | None = Field(0.5, gt=0, description="s; a keyframe at least this often (None: never by time)")


Kernel = Literal["none", "huber", "cauchy"]
Factorization = Literal["cholesky", "qr"]


class GraphConfig(Strict):
    """The iSAM2 pose graph: gauge prior, noise floors, robust kernel of loop factors, relinearization."""

    prior_sigmas: tuple[float, float, float] = Field((1e-3, 1e-3, 1e-3), description="m, m, rad")
    odometry_sigma_floor: tuple[float, float, float] = Field((1e-3, 1e-3, 1e-3), description="m, m, rad")
    wheels_with_icp: bool = Field(True, description="keep the wheel factor next to a successful ICP factor")
    recalibrate_wheel_factors: bool = Field(
        True, description="re-add the wheel factors from before the wheel translation scale was confident with it")
    bridge_sigmas: tuple[float, float, float] = Field(
        (1.0, 1.0, 0.5), description="m, m, rad: weak factor that keeps a keyframe whose updates failed in the chain")
    loop_kernel: Kernel = "cauchy"
    loop_kernel_scale: float = Field(3.0, gt=0, description="whitened residual units")
    loop_iterations: int = Field(3, ge=0, description="extra iSAM2 updates after a loop (reweighting)")
    relinearize_threshold: float = Field(0.01, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    factorization: Factorization = "cholesky"


class LoopClosureConfig(Strict):
    """Loop candidates (pose gate, place recognition), scan-matching verification, outlier removal."""

    enabled: bool = True
    skip_keyframes: int = Field(30, ge=1, description="the last N keyframes are never candidates")
    skip_distance: float = Field(5.0, ge=0, description="m of travel back along the chain never searched")
    search_radius: float = Field(1.5, gt=0, description="m added in quadrature to the pose uncertainty")
    gate_chi2: float = Field(13.82, gt=0, description="Mahalanobis^2 gate on (x, y), chi2 2 dof")
    max_pose_candidates: int = Field(2, ge=0)
    max_place_candidates: int = Field(2, ge=0)
    min_interval: int = Field(3, ge=1, description="keyframes between two loop searches")
    rings: int = Field(12, ge=2)
    sectors: int = Field(36, ge=4)
    max_radius: float = Field(6.0, gt=0, description="m, descriptor extent")
    ring_key_candidates: int = Field(10, ge=1, description="nearest ring keys re-ranked by the full descriptor")
    max_descriptor_distance: float = Field(0.35, ge=0, le=1, description="scan-context cosine distance")
    submap_keyframes: int = Field(6, ge=0, description="neighbours each side joined into a submap")
    submap: Literal["sequence", "space"] = Field(
        "sequence", description="submap of the candidate's sequential neighbours, or also of keyframes near it in space")
    submap_radius: float = Field(8.0, gt=0, description="m; 'space' submap: keyframes within it of the candidate")
    submap_cell: float = Field(1.0, gt=0, description="m; 'space' submap: one keyframe per cell and heading quadrant")
    submap_max_keyframes: int = Field(40, ge=0, description="'space' submap: at most this many, nearest first")
    submap_span: int | None = Field(
        None, ge=0, description="'space' submap: only keyframes at most this many keys from the candidate (None: any)")
    submap_line_of_sight: bool = Field(
        False, description="'space' submap: only keyframes whose scan saw the candidate's position (backend/scan_view.py)")
    min_points: int = Field(40, ge=3, description="fewer planar points: no search")
    yaw_guesses: tuple[float, ...] = Field((0.0, 0.3, -0.3), description="rad offsets of the ICP start")
    shift_guesses: tuple[float, ...] = Field((0.0, 1.0, -1.0), description="m along the guess's x axis")
    max_correspondence: float = Field(0.3, gt=0, description="m, ICP correspondence gate")
    max_iterations: int = Field(20, ge=1)
    min_fitness: float = Field(0.6, ge=0, le=1, description="share of scan points with a partner")
    fitness_over: Literal["all", "visible"] = Field(
        "all", description="fitness over all query points, or only those inside the submap scans' view (backend/scan_view.py)")
    view_beam_gap: float = Field(0.035, gt=0, description="rad; hits further apart in bearing leave an unseen gap")
    min_visible: float = Field(0.3, ge=0, le=1, description="'visible' fitness: share of query points inside the view needed")
    max_rmse: float = Field(0.12, gt=0, description="m, RMSE of the inlier correspondences")
    voxel_size: float = Field(0.1, gt=0, description="m, clouds thinned to one point per cell")
    ambiguity_chi2: float = Field(16.27, gt=0, description="Mahalanobis^2 between two distinct solutions")
    ambiguity_ratio: float = Field(0.8, gt=0, le=1, description="best score / other score above this: similar")
    normal_neighbours: int = Field(15, ge=3, description="at most this many submap points per line fit")
    normal_radius: float = Field(0.3, gt=0, description="m, submap points within it fitted per normal")
    min_linearity: float = Field(0.7, ge=0, le=1, description="1 - l_min/l_max below which a normal is unused")
    point_sigma: float = Field(0.05, gt=0, description="m, floor of the point-to-line residual sigma")
    max_variance: tuple[float, float, float] = Field((1.0, 1.0, 0.1), description="m^2, m^2, rad^2 cap")
    sigma_floor: tuple[float, float, float] = Field((0.05, 0.05, 0.02), description="m, m, rad")
    residual_chi2: float = Field(16.27, gt=0, description="loop removed above this chi2 after insertion (3 dof)")
    max_candidates: int = Field(1, ge=0, description="verifications per search (best first)")
    interval_after_loop: int = Field(3, ge=1, description="keyframes to the next search after an accepted loop")
    target_cache: int = Field(128, ge=1, description="candidate submaps kept prepared for registration")
    coarse_iterations: int = Field(4, ge=1, description="ICP steps from every start before refining the best")
    refine_starts: int = Field(2, ge=0, description="starts besides the first refined to max_iterations")
    refine_ratio: float | None = Field(6.0, ge=1, description="only starts whose coarse score is at most this "
                                       "times the best coarse score are refined (null: no limit)")
    convergence: float = Field(1e-4, gt=0, description="a start stops when its step (norm of dx m, dy m, "
                               "dyaw rad) is below this, as frontend.icp.convergence")
    degenerate_ratio: float = Field(0.0, ge=0, le=1, description="position information ratio below which the weak direction is inflated")
    weak_variance: float = Field(1.0, gt=0, description="m^2 along the weak direction of a degenerate match")
    min_degeneracy_ratio: float = Field(0.0, ge=0, le=1, description="position information ratio below which a match is refused")


class ReducedGraphConfig(Strict):
    """Reduced pose graph (backend/reduced_graph.py; Johannsson et al., ICRA 2013): a keyframe that
    falls on a place an existing node covers is attached to that node instead of becoming one."""

    enabled: bool = Field(False, description="attach keyframes to existing nodes (the graph grows with the area)")
    # 0 = the reduced graph from the first keyframe (Johannsson et al.); N > 0 = the full graph (every
    # keyframe a node, byte-identical to enabled: false) until it holds N nodes, then the reduced graph.
    # 1000: 2.7 round trips of the 200 s corridor, measured in docs/performance.md "Bounded memory"
    full_graph_nodes: int = Field(1000, ge=0, description="nodes the full graph may hold before keyframes attach")
    merge_distance: float = Field(0.3, gt=0, description="m; a node this close to the predicted pose may take it")
    merge_angle: float = Field(0.3, gt=0, description="rad; and its yaw this close")
    recent_travel: float = Field(1.0, ge=0, description="m of travel back along which nodes are recent")
    recent_merge_distance: float = Field(0.1, gt=0, description="m; a recent node must be this close")
    recent_merge_angle: float = Field(0.1, gt=0, description="rad; and its yaw this close")
    max_correction: float = Field(0.1, gt=0, description="m the registration may move the keyframe from the prediction")
    max_correction_angle: float = Field(0.05, gt=0, description="rad the registration may turn it")
    fuse_chi2: float = Field(16.27, gt=0, description="chi2 (3 dof) between a new edge and the one it is fused with")
    refuse_implausible: bool = Field(
        False, description="a too-large correction the graph's uncertainty cannot explain chains instead of making a node")
    second_opinions: int = Field(3, ge=0, description="other near nodes a too-large correction is asked of "
                                 "before the keyframe becomes a node (0 = none: the rule before)")
    agree_distance: float = Field(0.05, gt=0, description="m two registrations' placements of a keyframe may differ "
                                  "and agree")
    agree_angle: float = Field(0.03, gt=0, description="rad; and their yaw")
    chain_distance: float = Field(1.0, ge=0, description="m of travel a keyframe refused by every near node may "
                                  "stay on the odometry chain from the last node instead of becoming one (0 = never)")
    chain_angle: float = Field(0.5, gt=0, description="rad the chain may turn")
    full_place_nodes: int = Field(2, ge=0, description="nodes within full_place_distance / merge_angle of a keyframe "
                                  "that would become a node which keep it on the odometry chain instead (0 = off)")
    full_place_distance: float = Field(0.1, gt=0, description="m; the radius of that count")


class MemoryConfig(Strict):
    """C heap housekeeping of a long run (backend/allocator.py)."""

    # glibc keeps freed chunks resident; malloc_trim(0) returns their pages (docs/performance.md
    # "Reduced graph: odometry chain, allocator": ~2.8 MiB per call for ~0.7 ms every 100 keyframes)
    trim_every_keyframes: int = Field(100, ge=0, description="keyframes between two malloc_trim(0) "
                                      "(glibc only; 0 = never)")


class BackendConfig(Strict):
    kinematics: KinematicsConfig = KinematicsConfig()
    optimize: OptimizeConfig = OptimizeConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    graph: GraphConfig = GraphConfig()
    loop_closure: LoopClosureConfig = LoopClosureConfig()
    reduced_graph: ReducedGraphConfig = ReducedGraphConfig()
    memory: MemoryConfig = MemoryConfig()

    @model_validator(mode="after")
    def _merge_below_keyframe_spacing(self) -> "BackendConfig":
        """A keyframe admitted for its distance or turn must not fall within merge range of the node
        just behind it, or exploring would never add nodes."""
        rg, kf = self.reduced_graph, self.keyframes
        if rg.enabled and (rg.recent_merge_distance >= kf.min_distance or rg.recent_merge_angle >= kf.min_rotation):
            raise ValueError(f"reduced_graph.recent_merge_distance/recent_merge_angle ({rg.recent_merge_distance} m, "
                             f"{rg.recent_merge_angle} rad) must be below keyframes.min_distance/min_rotation "
                             f"({kf.min_distance} m, {kf.min_rotation} rad)")
        return self


def load_backend_config(path: str | Path | None = None) -> BackendConfig:
    """Validate the ``backend:`` section of a SLAM config (default ``configs/slam.yaml``).

    Raises ConfigError naming the file and key on a bad value or an unknown key.
    """
    return load_section(BackendConfig, "backend", path)
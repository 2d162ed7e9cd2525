"""The ``frontend:`` section of ``configs/slam.yaml``: merge, ICP odometry (and, from other
modules, Doppler and upsampler sub-sections). One :class:`FrontendConfig` validates it all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from mmwave_slam.configs import SLAM_CONFIG, load_section
from mmwave_slam.configs.robot import Strict

DEFAULT_SLAM_CONFIG = SLAM_CONFIG


class AccumulateConfig(Strict):
    """Join merged scans into one keyframe scan; a keyframe closes at the first limit reached."""

    scans: int = Field(5, ge=1, description="merged scans per keyframe")
    max_distance: float = Field(0.5, gt=0, description="m travelled (wheel odometry) within one keyframe")
    max_rotation: float = Field(0.5, gt=0, description="rad turned within one keyframe")
    max_time: float = Field(1.0, gt=0, description="s spanned by one keyframe")


class MergeConfig(Strict):
    """Collect radar frames over one period and merge them, motion-compensated, into ``base_link``."""

    period: float = Field(0.1, gt=0, description="s, merge period")
    deskew: bool = Field(True, description="move each frame to the merge time with wheel odometry")
    accumulate: AccumulateConfig = AccumulateConfig()


class IcpConfig(Strict):
    """Scan-to-local-map registration with kiss-icp on planar (z = 0) radar points."""

    voxel_size: float = Field(0.1, gt=0, description="m, local-map voxel edge")
    max_points_per_voxel: int = Field(20, ge=1)
    max_range: float = Field(6.0, gt=0, description="m from base_link; also the local-map radius")
    source_voxel_factor: float = Field(0.5, gt=0, description="scan down-sampled at this x voxel_size")
    max_iterations: int = Field(100, ge=1)
    convergence: float = Field(1e-4, gt=0, description="kiss-icp convergence criterion (twist norm)")
    max_correspondence: float = Field(0.5, gt=0, description="m, correspondence gate")
    kernel: float = Field(0.1, gt=0, description="m, Geman-McClure kernel scale")
    refine_iterations: int = Field(0, ge=0, description="point-to-line Gauss-Newton steps after kiss-icp")
    normal_neighbours: int = Field(15, ge=3, description="at most this many map points fitted per normal")
    normal_radius: float = Field(0.3, gt=0, description="m, map points within it fitted per normal")
    min_linearity: float = Field(0.7, ge=0, le=1, description="1 - l_min/l_max below which a normal is unused")
    point_sigma: float = Field(0.15, gt=0, description="m, floor of the point-to-line residual sigma")
    max_variance: tuple[float, float, float] = Field((1.0, 1.0, 0.1), description="m^2, m^2, rad^2 cap")
    min_points: int = Field(8, ge=3, description="fewer scan points: registration not attempted")
    min_correspondences: int = Field(8, ge=3)
    min_inlier_ratio: float = Field(0.4, ge=0, le=1, description="share of scan points with a correspondence")
    gate_chi2: float = Field(16.27, gt=0, description="Mahalanobis^2 gate vs wheels / Doppler (chi2 3 dof)")
    gate_floor: tuple[float, float, float] = Field((0.05, 0.05, 0.02), description="m, m, rad sigma floors")
    fuse_with_wheels: bool = Field(True, description="place scans in the map at the ICP+wheel fused pose")
    replace_map: bool = Field(False, description="SLAM pipeline: re-place the local map's scans at the "
                              "backend's optimized keyframe poses (docs/frontend.md 'Why the ICP over-rotates turns')")
    replace_delay: int = Field(3, ge=0, description="keyframes from a backend estimate to its use; the pipeline "
                               "uses max(this, pipeline.keyframe_lag), so inline and worker runs agree up to it")
    replace_scans: int = Field(100, ge=1, description="newest scans kept for a re-placement (a rebuilt map holds only these)")
    replace_min_shift: float = Field(0.005, ge=0, description="m, rebuild the map only when a scan's points move more")


class DopplerConfig(Strict):
    """Doppler ego-velocity (RANSAC + least squares on v_r = -d . v_sensor) and moving-point flags.

    Thresholds are in velocity bins: multiples of the chirp's velocity resolution (m/s), so they
    follow the sensor; ``velocity_resolution`` overrides the chirp-derived value (m/s).
    """

    enabled: bool = Field(True, description="estimate ego-velocity and flag moving points")
    single_radar_model: Literal["planar", "3d"] = Field("planar", description="sensor velocity unknowns")
    estimate_lateral: bool = Field(False, description="multi-radar: also solve base_link lateral speed")
    velocity_resolution: float | None = Field(None, gt=0, description="m/s; None = from the chirp file")
    inlier_threshold_bins: float = Field(1.0, gt=0, description="RANSAC inlier |residual|, velocity bins")
    moving_threshold_bins: float = Field(1.0, gt=0, description="|residual| above: moving point, bins")
    noise_floor_bins: float = Field(0.29, gt=0, description="floor of the residual sigma, bins")
    ransac_hypotheses: int = Field(100, ge=1, description="minimal-set hypotheses per solve")
    refine_iterations: int = Field(2, ge=1, description="least-squares / re-classify rounds")
    min_points: int = Field(5, ge=2, description="fewer valid points (or inliers): refuse")
    min_inlier_fraction: float = Field(0.3, ge=0, le=1, description="fewer inliers than this share: refuse")
    min_spread: float = Field(0.1, gt=0, description="smallest singular value / sqrt(N) of the design matrix")
    wheel_prediction: bool = Field(True, description="seed the solve with the wheel (v, w), RANSAC as fallback")
    prediction_tolerance: float = Field(0.1, ge=0, description="prediction gate widening, share of |predicted v_r|")
    prediction_min_fraction: float = Field(0.5, ge=0, le=1, description="fewer inliers from the prediction: RANSAC")


class UpsampleConfig(Strict):
    """Filter and upsampler of a merged scan (thesis 4.2.5, Algorithm 3; frontend/upsample.py).

    Clusters are runs of points sorted by bearing about ``base_link``; holes are counted in beams of
    ``beam_increment`` rad. Synthetic points fill holes inside each cluster's convex hull.
    """

    enabled: bool = Field(False, description="run the filter and upsampler")
    beam_increment: float = Field(0.0058, gt=0, description="rad per beam (merged LaserScan increment)")
    window: int = Field(7, ge=1, description="points in the moving average of range")
    max_hole_beams: int = Field(10, ge=0, description="empty beams bridged inside one cluster")
    range_gap: float = Field(0.3, gt=0, description="m, moving-average range step that splits a cluster")
    range_gap_ratio: float = Field(0.1, ge=0, description="extra split threshold per metre of range")
    min_cluster_points: int = Field(3, ge=3, description="smaller clusters pass through unfiltered")
    drop_small_clusters: bool = Field(False, description="drop (and count) clusters below min_cluster_points")
    sor_neighbors: int = Field(6, ge=1, description="k nearest neighbours in statistical outlier removal")
    sor_std_ratio: float = Field(2.0, gt=0, description="outlier: mean k-NN distance > mean + ratio x std")
    spacing: float = Field(0.05, gt=0, description="m, densest spacing of synthetic points along a hole")
    max_fill_chord: float = Field(0.15, gt=0, description="m, longer holes (chord between their ends) stay empty")
    noise_std: float = Field(0.0, ge=0, description="m, radial Gaussian noise of synthetic points")


class FrontendConfig(Strict):
    """Every frontend stage's parameters (``frontend:`` in slam.yaml)."""

    merge: MergeConfig = MergeConfig()
    icp: IcpConfig = IcpConfig()
    doppler: DopplerConfig = DopplerConfig()
    upsample: UpsampleConfig = UpsampleConfig()

    @model_validator(mode="after")
    def _consistent(self) -> "FrontendConfig":
        if self.icp.max_correspondence < self.icp.kernel:
            raise ValueError(f"icp.max_correspondence {self.icp.max_correspondence} must be >= icp.kernel "
                             f"{self.icp.kernel}")
        return self


def load_frontend_config(path: str | Path | None = None) -> FrontendConfig:
    """Validate the ``frontend:`` section of a SLAM config (default ``configs/slam.yaml``).

    Raises ConfigError naming the file and key on a bad value or an unknown key.
    """
    return load_section(FrontendConfig, "frontend", path)
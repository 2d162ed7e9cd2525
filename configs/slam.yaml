# SLAM pipeline parameters, one section per stage. Each stage validates only its own section
# (backend: mmwave_slam.backend.config.BackendConfig). Units SI, angles in radians.
backend:
  kinematics:
    # Integrator of the differential-drive unicycle between wheel messages (thesis 3.1.1):
    # euler (3.1-3.3), rk2 (3.4-3.6) or exact (arc; 3.7-3.8 with the 1/omega the thesis drops).
    integrator: exact
    # Wheel rate between two messages: zoh = the latest message holds until the next one
    # (what the drive board reports: a rate averaged over its own sample period);
    # mean = average of the two messages (trapezoidal rule on the wheel angles).
    hold: zoh
    # A query may extrapolate the last wheel rate this far past the last message (s):
    # 5 periods of the 50 Hz encoder stream (configs/robots/thesis_3radar.yaml encoders.rate_hz).
    max_hold: 0.1
    # White noise on each measured wheel rate, rad/s/sqrt(Hz) (= rad/sqrt(s) of wheel angle).
    # Engineering estimate, not calibrated: the thesis gives no encoder noise. The CAN rpm field
    # quantizes the wheel rate to 2 pi/60/43.25 = 2.4e-3 rad/s; at 50 Hz that alone is only
    # 2.4e-3/sqrt(12)/sqrt(50) = 1e-4 rad/sqrt(s). 1e-2 leaves room for timing jitter.
    wheel_rate_noise_density: 0.01
    # Slip-like noise growing with wheel travel: variance of a wheel's angle increment per
    # radian turned, rad^2/rad. 2.5e-3 = a 5 % standard deviation over one wheel radian
    # (engineering estimate in the range of the alpha parameters of Thrun et al.,
    # Probabilistic Robotics, 2005, sect. 5.4; the thesis's gmapping srr/stt are 0.01-0.02).
    # Measured (docs/backend.md "Factor consistency"): 17x the simulator's per-step error variance,
    # but it covers undetected one-wheel slips (16 mrad); the per-step-honest 1e-4 lost 5 cm on seed 2.
    wheel_slip_variance: 0.0025
    # Wheel messages kept in RAM (up to twice this; older ones in a scratch file, read back by
    # pose(t) at old times, e.g. the run's odometry at every frame): 16384 = 5.5 min at 50 Hz
    # (docs/performance.md "Bounding the pipeline's records").
    history_in_memory: 16384
    # Online wheel calibration (backend/calibration.py, docs/backend.md "Wheel calibration"):
    # true translation = k_t x wheel translation, true yaw = k_yaw x wheel yaw, estimated by
    # recursive weighted least squares from Doppler ego-velocities and well-constrained ICP steps.
    calibration:
      enabled: true
      estimate_yaw: true         # k_yaw = (1 + radius error) / (1 + wheel-base error)
      # Prior: nominal geometry, 5 % sigma (tyre wear and load change a radius by ~1-3 %; an
      # engineering bound, not measured). Sim truth: radius +0.8 %, base -1.5 % (configs/sim.yaml).
      prior_scale: 1.0
      prior_sigma: 0.05
      yaw_prior_scale: 1.0
      yaw_prior_sigma: 0.05
      # Sources, chosen by measurement against ground truth on the 200 s corridor (docs/backend.md
      # "Wheel calibration"): radar ICP steps underestimate the forward motion by 2-8 % even where
      # well constrained (specular wall returns travel with the robot), so they are off for the
      # translation; ICP yaw is within 0.3 % of the truth; Doppler forward speed within 0.35 %,
      # Doppler yaw rate 1.4 % low (small lever arms), so off for the yaw. (The 0.35 % was the
      # elevation-window bias, now modelled: doppler_elevation_sigma below.)
      icp_translation: false
      icp_yaw: true
      doppler_translation: true
      doppler_yaw: false
      # One radar with a short lever arm (turtlebot3_1radar, 0.07 m) cannot observe the yaw rate, so
      # the joint (v, w) Doppler solve is refused on every scan (spread < frontend.doppler.min_spread);
      # true: then solve v alone with w held at the wheel yaw rate (lab_room 120 s: 0 -> 851 k_t
      # samples, k_t 1.0087 +- 0.006, true 1.008; docs/backend.md "One radar").
      doppler_speed_only: true
      # ICP steps: enough motion, and ICP constrained along it (the corridor axis sits at the 1 m^2
      # cap of frontend.icp.max_variance, the yaw cap at 0.1 rad^2).
      min_translation: 0.02      # m
      min_rotation: 0.02         # rad
      max_icp_forward_sigma: 0.03  # m
      max_icp_yaw_sigma: 0.1     # rad
      icp_sigma_floor: [0.005, 0.005, 0.002]   # m, m, rad (radar point ~ range cell 4 cm / sqrt(N))
      # Doppler samples (one per merge period): wheel speed and yaw rate large enough to carry
      # information; floor on the Doppler solve's covariance (0.01 m/s ~ 1/10 velocity bin).
      min_speed: 0.1             # m/s
      min_yaw_rate: 0.2          # rad/s
      doppler_sigma_floor: [0.01, 0.02]        # m/s, rad/s
      # Elevation noise of the radars (rad), for the Doppler speed's elevation-window bias
      # (backend/doppler_scale.py): the simulator's elevation_noise (configs/sim.yaml: the IWR1843AOP
      # measures elevation with 2 antenna rows, so it is poor); 0 = not modelled. Measured (200 s corridor
      # seed 1): k_t 1.0033 -> 1.0082 (true 1.008), docs/backend.md "Doppler elevation bias".
      doppler_elevation_sigma: 0.05
      gate_chi2_2dof: 9.21       # chi2(2) 99 %
      gate_chi2_1dof: 6.63       # chi2(1) 99 %
      # The stated ICP / Doppler covariances are conservative (measured variance factors ~0.1 / ~0.6);
      # after min_samples the a posteriori variance factor rescales them, never below this floor.
      min_variance_factor: 0.01
      # A scale is applied once 1-sigma < 0.3 % (translation; well below the 0.8 % it has to remove)
      # or 1 % (yaw; the simulated yaw error is 2.3 %: applying the estimate lowers the expected yaw
      # error once its sigma is below the error it removes) after 30 accepted samples; |k - 1| > 0.2 is
      # never applied (a mis-configured robot, not wear). Yaw 0.6 % -> 1 %: applied from ~87 s instead
      # of ~164 s on the 200 s corridor, ATE 0.051 -> 0.035 m (seeds 2/3: 0.071/0.079 -> 0.050/0.051 m;
      # docs/backend.md "Wheel calibration"; before the Doppler elevation model it gave no gain).
      confident_sigma: 0.003
      yaw_confident_sigma: 0.01
      min_samples: 30
      max_deviation: 0.2
  optimize:
    method: lm               # lm | gn | dogleg (gtsam nonlinear optimizers)
    init: file               # file | chordal | spanning_tree
    # Stopping rules (gtsam NonlinearOptimizerParams). gtsam's defaults are 100 / 1e-5 / 1e-5;
    # tighter tolerances reach the optimum of the benchmark graphs to < 1e-8 relative.
    max_iterations: 200
    relative_error_tol: 1.0e-10
    absolute_error_tol: 1.0e-10
    # Gauge: a prior on the first pose at its initial value (m, m, rad standard deviations).
    # Tiny, so it fixes the frame without changing the optimum; not counted in chi2.
    anchor_sigmas: [1.0e-6, 1.0e-6, 1.0e-8]
  keyframes:
    # An accumulated scan becomes a graph keyframe after this much motion or time since the last:
    # the thesis's gmapping linearUpdate 0.2 m, angularUpdate 0.2 rad, temporalUpdate 0.5 s.
    min_distance: 0.2
    min_rotation: 0.2
    max_interval: 0.5          # s; null = never by time alone
  graph:
    prior_sigmas: [1.0e-3, 1.0e-3, 1.0e-3]        # m, m, rad: gauge prior on the first pose
    # Added in quadrature to every odometry covariance: a standing robot's wheel covariance is 0
    # (engineering choice, 1 mm / 1 mrad, far below one keyframe's real uncertainty).
    odometry_sigma_floor: [1.0e-3, 1.0e-3, 1.0e-3]
    # Keep the wheel factor next to a successful ICP factor: the ICP covariance along a corridor is
    # only its max_variance cap, so the wheels carry that direction (false = wheels only on failure).
    wheels_with_icp: true
    # Once the wheel translation scale is confident (kinematics.calibration, ~20-25 s into the corridor), the
    # wheel factors of the keyframes before it (still at scale 1: 0.8 % short) are re-added with it, in one
    # extra iSAM2 update (backend/wheel_recalibration.py; docs/backend.md "Wheel calibration").
    recalibrate_wheel_factors: true
    # A keyframe whose update fails twice (with its factors, then on its wheel factor alone) enters on
    # this weak, well-conditioned factor so later keyframes still connect (engineering choice: looser
    # than any real keyframe step; counted as graph_update_failures.bridged in metrics.json).
    bridge_sigmas: [1.0, 1.0, 0.5]
    # Robust kernel of loop factors (whitened units). Cauchy(1.0) was seen to reject true loops once
    # drift grows (task brief); 3.0 with 3 extra reweighting updates reaches the Gaussian optimum on the
    # square test (tests/test_graph.py) while a wrong loop keeps a chi2 > 100.
    loop_kernel: cauchy        # none | huber | cauchy
    loop_kernel_scale: 3.0
    loop_iterations: 3         # extra iSAM2 updates after a loop (robust reweighting converges)
    # iSAM2 relinearization (gtsam defaults 0.1 / 10); 0.01 and every update keep the online estimate
    # within ~1e-4 of batch LM at ~0.2 ms per update (docs/backend.md "Pose graph").
    relinearize_threshold: 0.01
    relinearize_skip: 1
    factorization: cholesky    # cholesky | qr
  loop_closure:
    enabled: true
    # Candidates (docs/backend.md "Loop closure"). Engineering choices for 0.2-0.25 m keyframes:
    skip_keyframes: 30         # ~7 m of the chain behind the robot is never a loop
    skip_distance: 5.0         # m of travel back along the chain never searched
    search_radius: 1.5         # m, added in quadrature to the marginal x, y covariance (scan overlap)
    gate_chi2: 13.82           # chi2(2 dof) 99.9 %: position within the pose uncertainty
    max_pose_candidates: 2
    max_place_candidates: 2
    min_interval: 3            # keyframes between two searches (bounds the cost per keyframe)
    # Scan context (Kim & Kim, IROS 2018: 20 rings x 60 sectors for 80 m lidar); coarser for the
    # ~250-point radar keyframe cloud within 6 m (the ICP local-map radius, frontend.icp.max_range).
    rings: 12
    sectors: 36
    max_radius: 6.0
    ring_key_candidates: 10    # Kim & Kim re-rank 10 ring-key neighbours
    max_descriptor_distance: 0.35   # cosine distance; Kim & Kim use 0.13-0.15 on dense lidar
    submap_keyframes: 6        # neighbours each side in a submap (~1.5 m of corridor each way)
    # Submap a candidate is verified against: "sequence" = the candidate and submap_keyframes neighbours each
    # side; "space" = also the keyframes of any time (eligible for the query) within submap_radius of it, one per
    # submap_cell cell and heading quadrant, at most submap_max_keyframes nearest first, so a place revisited the
    # other way meets the scans that looked at it from further along (docs/carmen.md "The full Intel log").
    submap: sequence
    submap_radius: 8.0         # m; about the far side of a corridor junction (engineering choice)
    submap_cell: 1.0           # m; 2 keyframes apart at min_distance 0.5 m
    submap_max_keyframes: 40   # bounds the submap's cost (~40 x 180 laser points before thinning)
    submap_span: null          # keys from the candidate a spatial submap draws from (null: any time)
    # true: only keyframes whose scan has a line of sight to the candidate (no room behind a wall). Mixed on the
    # full Intel log at 6 m without a span (full 0.287 -> 0.153 m, 600 s prefix 0.100 -> 0.132 m; docs/carmen.md)
    submap_line_of_sight: false
    min_points: 40
    # Verification: point-to-line ICP from 3 x 3 starts (yaw +-0.3 rad, +-1 m along the guess's x).
    yaw_guesses: [0.0, 0.3, -0.3]
    shift_guesses: [0.0, 1.0, -1.0]
    max_correspondence: 0.3    # m, as frontend.icp.max_correspondence
    max_iterations: 20
    min_fitness: 0.6           # share of query points with a partner; same-place matches measured > 0.9
    # Which query points the fitness counts (backend/scan_view.py): "all", or "visible" = only those inside
    # the view of the candidate submap's scans (the fan from each scan's origin to its hits; bearings with no
    # hit within view_beam_gap are unseen), so a place revisited the other way is not refused for the part
    # of the query the submap never saw. Needs dense scans (a laser); sparse radar hits leave no fan.
    fitness_over: all
    view_beam_gap: 0.035       # rad; 2 beams of a 1 deg SICK LMS scan (one missing return still bridged)
    min_visible: 0.3           # share of the query that must lie in the submap's view ("visible" only)
    max_rmse: 0.12             # m; same-place matches measured 0.03-0.06 m
    voxel_size: 0.1            # m, as frontend.icp.voxel_size
    ambiguity_chi2: 16.27      # chi2(3 dof) 99.9 %: two solutions this far apart are distinct
    ambiguity_ratio: 0.8       # score ratio above which a distinct solution is "as good"
    normal_neighbours: 15      # line fits as frontend.icp (normal_neighbours, normal_radius, min_linearity)
    normal_radius: 0.3
    min_linearity: 0.7
    point_sigma: 0.05          # m, as frontend.icp.point_sigma
    max_variance: [1.0, 1.0, 0.1]   # m^2, m^2, rad^2, as frontend.icp.max_variance
    sigma_floor: [0.05, 0.05, 0.02] # m, m, rad added to the loop covariance (as frontend.icp.gate_floor)
    residual_chi2: 16.27       # chi2(3 dof) 99.9 %: a loop above it after re-optimization is removed
    # Work budget per search (docs/backend.md "Loop search cost"; engineering choices measured on the
    # 200 s corridor run): at most max_candidates verifications, best first; a search that accepted a
    # loop is followed by the next one only after interval_after_loop keyframes.
    max_candidates: 1
    interval_after_loop: 3
    target_cache: 128          # prepared candidate submaps kept (LRU; bounds memory on long runs)
    # Coarse-to-fine: every start runs coarse_iterations ICP steps, then the first start and the
    # refine_starts best others continue to max_iterations (all starts in one vectorized KD query).
    coarse_iterations: 4
    refine_starts: 2
    # ...of those, only the starts whose coarse score is <= refine_ratio x the best coarse score (null: all).
    # Measured on the 114 + 114 + 65 verifications of the 200 s corridor (seeds 1, 2) and the Intel 600 s
    # prefix: a distinct start that ends as good as the chosen one (what makes a match "ambiguous") had
    # at most 3.6 x the best coarse score, so 6 leaves a margin; same verdicts, 21 % fewer KD-tree
    # queries on Intel, none fewer on the corridor (docs/performance.md "Keyframe side, session 3").
    refine_ratio: 6.0
    # A start stops when its step is below this (kiss-icp's default, as frontend.icp.convergence). 1e-5
    # ran most refined starts to max_iterations; 1e-4 gives the same 114 verdicts on the 200 s corridor
    # with accepted poses within 3.3 mm and ~18 % less verification CPU (docs/performance.md).
    convergence: 1.0e-4
    # Corridor aliasing: the along-corridor information of a match is weak. Below degenerate_ratio
    # (weakest / strongest eigenvalue of the x, y information) the weak direction's variance is raised
    # to weak_variance m^2 (the loop then fixes only the cross-corridor offset and yaw); below
    # min_degeneracy_ratio the match is refused ("degenerate").
    degenerate_ratio: 0.0
    weak_variance: 1.0
    min_degeneracy_ratio: 0.0
  reduced_graph:
    # Reduced pose graph (Johannsson, Kaess, Fallon, Leonard, ICRA 2013; docs/backend.md "Reduced pose
    # graph"): a keyframe whose predicted pose is within merge_distance / merge_angle of an existing node
    # and whose local cloud registers on that node's submap (loop_closure verification) is attached to
    # the node; the odometry since the last node becomes (or is fused into) a node-to-node factor.
    # On by default with a budget: the full graph (every keyframe a node, the same bytes as enabled: false)
    # until it holds full_graph_nodes nodes, then keyframes attach. 1000 = 2.7 round trips of the 200 s
    # corridor: the 200 s corridor (372 keyframes) and the 120 s demo never reach it; the 30-minute
    # repeated route then holds 1111 nodes instead of 3446 (with the odometry chain below), final ATE
    # 0.039-0.071 m per 5-minute window.
    # docs/performance.md "Bounded memory", "Memory over 60 minutes", "Reduced graph: implausible corrections".
    enabled: true
    full_graph_nodes: 1000
    # A node on the route (one every 0.2 m) is within 0.1 m along it of a revisiting keyframe; 0.3 m /
    # 0.3 rad more take the lateral and heading spread of a repeated drive (engineering choice).
    merge_distance: 0.3
    merge_angle: 0.3
    # Nodes created within recent_travel m of the robot's path are the ones it just left: they take a
    # keyframe only within half the keyframe spacing (keyframes.min_distance / min_rotation 0.2 m,
    # 0.2 rad), so driving on new ground adds nodes while standing still or creeping does not.
    recent_travel: 1.0
    recent_merge_distance: 0.1
    recent_merge_angle: 0.1
    # Attach only where the graph already agrees with the scans (engineering choice, ~2 sigma of a
    # registration). A larger correction is a loop still to close: the keyframe becomes a node the loop
    # closer sees.
    max_correction: 0.1
    max_correction_angle: 0.05
    fuse_chi2: 16.27           # chi2(3 dof) 99.9 %, as loop_closure.residual_chi2
    # true: such a correction makes a node only where the graph is unsure enough to be that far off (chi2,
    # 3 dof, under the two nodes' summed iSAM2 marginals within fuse_chi2); beyond that it is
    # refused_implausible (on the 30-minute route mostly ~1 m corridor aliases) and may chain. Off: it halves
    # the new nodes of 30 minutes (111 -> 58, ATE 0.0534 -> 0.0516 m) but saves 10 of 1129 nodes over 60
    # minutes at ATE 0.0470 -> 0.0561 m (one 5-minute window 0.063 -> 0.104 m), with the same RSS.
    # docs/backend.md "Reduced pose graph", docs/performance.md "Reduced graph: implausible corrections".
    refuse_implausible: false
    # A keyframe in mapped ground (a node within merge range) whose attachment is refused (not for a
    # correction that may be a loop to close) stays on the odometry chain from the previous keyframe's node
    # (offset = the composed ICP/wheel increment and its covariance) until the chain has run chain_distance
    # m / turned chain_angle rad since the last node or verified attachment; then (or in unmapped ground)
    # it becomes a node as before. 30-minute run: 1071 nodes instead of 1226, ATE 0.042 m instead of 0.050
    # (docs/performance.md "Reduced graph: odometry chain, allocator"); 0 = every refused keyframe a node.
    # A too-large correction is asked of up to second_opinions other near nodes (other passes, nearest
    # first): one registering the keyframe within max_correction of the prediction takes it (the first was
    # an alias); one putting it within agree_distance / agree_angle of where the first did shows the
    # prediction (the keyframe's offset) is off: it is re-anchored there without a factor (at most
    # merge_distance / merge_angle from the prediction, never twice in a row). Only then does the rule
    # above decide. 0 = never asked (the rule before). 60-minute repeated route: 19 nodes after the budget
    # instead of 129 (~+2 per 5 minutes instead of ~+11), whole-run ATE 0.0488 m instead of 0.0470 (30 minutes:
    # 0.0511 / 0.0509 / 0.0581 m against 0.0534 / 0.0498 / 0.0504 over budgets 1000 / 990 / 1010, inside the
    # ~14 mm spread of any change in the decisions); docs/performance.md "Reduced graph: bounded on a repeated route".
    second_opinions: 3
    agree_distance: 0.05       # m, ~1 sigma of a registration
    agree_angle: 0.03          # rad
    chain_distance: 1.0
    chain_angle: 0.5
    # A keyframe that would become a node (any refusal, a too-large correction included) where
    # full_place_nodes nodes already lie within full_place_distance m / merge_angle of its prediction stays
    # on the odometry chain instead (outcome place_full; 0 = off): one node a pass at most 0.1 m away
    # along the route's 0.2 m spacing, so 2 = the place was mapped by two passes. Six-hour repeated route
    # (seed 1): 45 nodes after the budget instead of 194 (+4 per hour at the end instead of +35), whole-run
    # ATE 0.0417 m instead of 0.0433; 60 / 120 minutes: 0.0447 / 0.0541 m against 0.0488 / 0.0456, inside the
    # spread of a changed decision sequence. docs/performance.md "Six hours on the repeated route".
    full_place_nodes: 2
    full_place_distance: 0.1   # m
  memory:
    # glibc keeps freed chunks resident; malloc_trim(0) every N keyframes returns their whole pages to
    # the OS (no-op without glibc; 0 = never). docs/performance.md "Reduced graph: odometry chain, allocator".
    trim_every_keyframes: 100
frontend:
  merge:
    # Radar frames collected per merged scan, s: the thesis's pointcloud_to_laserscan scan_time 0.1 s.
    period: 0.1
    # Motion-compensate each frame from its own time to the merge time with wheel odometry
    # (the thesis's laser merger did not; docs/frontend.md "Merge" measures what it buys).
    deskew: true
    accumulate:
      # Merged scans joined into one keyframe scan for ICP: one merged 3-radar scan holds ~50
      # points (real /scan_multi sample: 45 returns), too sparse to register; 5 scans = 0.5 s.
      scans: 5
      max_distance: 0.5        # m; half the 1.5 m corridor width (thesis scenario 2), engineering choice
      max_rotation: 0.5        # rad (~30 deg); the radar azimuth FOV is +-80 deg (chirp file)
      max_time: 1.0            # s; bounds the keyframe age when the robot stands still
  icp:
    # kiss-icp (Vizzo et al., RA-L 2023) tuned for sparse planar radar (docs/frontend.md "ICP odometry").
    voxel_size: 0.1            # m; kiss-icp uses max_range/100 for lidar; radar range noise ~1-5 cm
    max_points_per_voxel: 20   # kiss-icp default
    max_range: 6.0             # m; > the 3.5 m front radar range window, keeps ~2 m of history behind
    source_voxel_factor: 0.5   # scan down-sampled at 0.5 x voxel_size (kiss-icp's frame_downsample)
    max_iterations: 100        # kiss-icp default is 500; converges in < 20 on these scans
    convergence: 1.0e-4        # kiss-icp default
    max_correspondence: 0.5    # m; fixed gate instead of kiss-icp's adaptive 3 sigma (starts at 2 m); swept 0.3/0.5
    kernel: 0.1                # m; Geman-McClure scale, ~ sigma/3 of kiss-icp
    # Optional point-to-line Gauss-Newton steps after kiss-icp's point-to-point result. Off: on the
    # corridor sweep (docs/frontend.md) 10 steps gave more drift (0.86-1.4 %) than none.
    refine_iterations: 0
    normal_neighbours: 15      # at most this many map points fitted per normal (covariance only)
    normal_radius: 0.3         # m; neighbours within this radius: ~3 voxels along a wall
    min_linearity: 0.7         # 1 - l_min/l_max; a line fit below this gives no normal
    point_sigma: 0.15          # m; floor of the residual sigma. Swept 0.05/0.15/0.3 (docs/frontend.md): radar
                               # points snap to range x azimuth cells, so residuals are not independent
    max_variance: [1.0, 1.0, 0.1]   # m^2, m^2, rad^2: covariance cap along unconstrained directions
    min_points: 8              # fewer points than this: no registration (engineering choice)
    min_correspondences: 8
    min_inlier_ratio: 0.4      # share of scan points within max_correspondence of the map
    gate_chi2: 16.27           # chi2(3 dof) 99.9 %: ICP vs wheel (and Doppler) increment
    gate_floor: [0.05, 0.05, 0.02]  # m, m, rad added in quadrature to the gate covariance
    # true: scans enter the local map at the ICP+wheel information-weighted pose (the graph then
    # adds the wheels again as their own factor); false: at the ICP-only pose, so the raw ICP deltas
    # chain and the wheels are counted once. Measured (docs/pipeline.md "Known limits"): ATE
    # true -> false corridor 200 s 0.060 -> 0.066 m, lab_room 30 s 0.022 -> 0.032, lab_room 60 s
    # 0.103 -> 0.090, Intel 200 s (slam_lidar.yaml) 0.140 -> 0.081 m. For the sparse radar the fused
    # pose is kept (better on the thesis corridor; with false, corridor aliasing let a 3.2 m-wrong
    # scan-context loop through: tests/test_loop_closure.py); the lidar profile uses false.
    fuse_with_wheels: true
    # Re-place the local map's scans at the backend's optimized keyframe poses (frontend/local_map.py,
    # backend/pipeline.py; docs/frontend.md "Why the ICP over-rotates turns"): the poses right after
    # keyframe n - replace_delay are applied when keyframe n is added (the pipeline uses at least
    # pipeline.keyframe_lag, so inline and worker runs agree). A rebuild keeps only the newest
    # replace_scans scans and happens when one moves by > replace_min_shift (m). Measured, 200 s corridor
    # seeds 1-5, keyframe ATE mean 0.0455 -> 0.0529 m (delay 3): off for the radar.
    replace_map: false
    replace_delay: 3
    replace_scans: 100
    replace_min_shift: 0.005
  doppler:
    # Doppler ego-velocity and moving-point rejection (frontend/doppler.py; docs/frontend.md
    # "Doppler ego-velocity"). Model: a static point's radial velocity is v_r = -(d . v_sensor),
    # d the unit vector radar -> point (TI SDK sign: positive = moving away).
    enabled: true
    single_radar_model: planar   # planar (v_z = 0 in the radar frame: a level radar on a ground robot) | 3d
    estimate_lateral: false      # multi-radar: non-holonomic differential drive, lateral speed 0 (Kellner 2014)
    velocity_resolution: null    # m/s; null = the chirp file's lambda / (2 N_loops T_c) (io/ti_chirp.py)
    inlier_threshold_bins: 1.0   # |residual| < 1 velocity bin: quantization alone spans +-0.5 bin
    moving_threshold_bins: 1.0   # same gate for "moving" (docs/frontend.md: detection vs false flags)
    noise_floor_bins: 0.29       # sigma floor 1/sqrt(12) bin: the uniform quantization error of the bin grid
    ransac_hypotheses: 100       # P(one all-inlier set) > 0.99 needs 7 (2-pt) / 11 (3-pt) at 30 % outliers, 70 (3-pt) at 60 %
    refine_iterations: 2         # least squares on inliers, re-classify, once more (engineering choice)
    min_points: 5                # fewer valid points or inliers: refuse (min. set 2-3 plus redundancy)
    min_inlier_fraction: 0.3     # fewer static-consistent points than this share: refuse (crowded / ambiguous)
    min_spread: 0.1              # smallest singular value / sqrt(N) of the design matrix (~ rad of angular spread)
    # Seed the solve with the wheel odometry's (v, w) over the merge period instead of RANSAC
    # (docs/frontend.md "Wheel-seeded solve"): its inliers, gated at the inlier gate widened by
    # prediction_tolerance of each point's predicted |v_r|, start the same least-squares refinement
    # (re-gated around the Doppler solution, so the wheel scale does not enter the result). RANSAC
    # runs when fewer than prediction_min_fraction of the valid points end up inliers or the solution
    # leaves that gate (slip, stalled or stale wheels). Tolerance 0.1: 5x the wheel scale errors the
    # calibration sees (0.8 % / 2.3 %, docs/backend.md); min fraction 0.5: a static majority, above
    # min_inlier_fraction (engineering choice).
    wheel_prediction: true
    prediction_tolerance: 0.1
    prediction_min_fraction: 0.5
  upsample:
    # Filter and upsampler of each merged scan (thesis 4.2.5, Algorithm 3; frontend/upsample.py,
    # docs/frontend.md "Filter and upsampler"). Off by default: on 3 simulated 60 s corridor runs it
    # raised map F1 only 0.676 -> 0.681 and ICP error was better on 2 runs, worse on 1 (median worse).
    enabled: false
    beam_increment: 0.0058     # rad; the thesis's merged /scan_multi increment (shared/data/README.md)
    window: 7                  # points in the moving average of range (thesis filter node)
    max_hole_beams: 10         # empty beams bridged in a cluster (0.058 rad); real sample holes: 5 beams
    range_gap: 0.3             # m; range step that splits a cluster, ~7 range bins of the 0.041 m chirp resolution
    range_gap_ratio: 0.1       # + 10 % of the range: grazing walls grow in range quickly (engineering choice)
    min_cluster_points: 3      # a 2-D hull needs 3 points; smaller clusters pass through
    drop_small_clusters: false # true raised sim map precision 0.71 -> 0.80 but drops ~1/3 of the points
    sor_neighbors: 6           # k of the outlier test: the moving-average window minus the point itself
    sor_std_ratio: 2.0         # Open3D remove_statistical_outlier tutorial value
    spacing: 0.05              # m; one synthetic point per 5 cm map cell (thesis gmapping delta 0.05)
    max_fill_chord: 0.15       # m; longer holes bridge different surfaces (sim: p90 wall distance 0.14 -> 0.03 m)
    noise_std: 0.0             # m; radial noise of synthetic points (thesis: "normal distribution"); 0 measured as good
mapping:
  grid:
    # Log-odds occupancy grid (mapping/grid.py; docs/mapping.md). Clamps apply when the grid is read.
    resolution: 0.05           # m; the thesis's gmapping delta (shared/data seed_robot/maps/*.yaml)
    l_occupied: 0.85           # log-odds of p_hit 0.7 (OctoMap default, Hornung et al. 2013)
    l_free: -0.4               # log-odds of p_miss 0.4 (OctoMap default)
    l_min: -2.0                # p 0.12 (OctoMap clamping_thres_min)
    l_max: 3.5                 # p 0.97 (OctoMap clamping_thres_max)
    step_fraction: 0.5         # ray samples every half cell (engineering choice: a corner cut may be missed)
    skip_moving: true          # Doppler-flagged moving points are not drawn (frontend/doppler.py)
    pose_threshold: 0.02       # m; keyframes that moved less after a loop closure are not re-drawn
    angle_threshold: 0.0087    # rad (0.5 deg); ditto
    radar:
      miss_clears: false       # a radar's silence is not free space (no return != nothing there)
      # m kept untouched before each return: ~2.4 range bins of the 0.041 m chirp resolution; sim sweep
      # 0 / 0.05 / 0.1 / 0.2 m gave F1 0.730 / 0.754 / 0.761 / 0.758, false free 0.23 / 0.07 / 0.03 / 0.03
      free_margin: 0.1
      max_range: null          # m; null = every return the frontend kept (its range windows apply)
    laser:
      miss_clears: true        # a lidar max-range beam did see nothing up to its range
      miss_range: 10.0         # m; misses clear at most this far (engineering choice, < gmapping maxUrange)
      free_margin: 0.0
      max_range: null
  export:
    occupied_thresh: 0.65      # ROS map_server / the thesis's map yaml files
    free_thresh: 0.196         # ditto
  pointmap:
    voxel_size: 0.05           # m; one point per map cell (thesis resolution)
  postprocess:
    remove_isolated: true
    min_component_cells: 3     # 8-connected occupied blobs below 3 cells are radar clutter
    straighten: true
    ransac_hypotheses: 200     # 2-cell hypotheses per round, the second cell among the first's 16 nearest
    line_tolerance: 0.075      # m; 1.5 cells: a wall drawn 1-2 cells thick
    min_line_cells: 20         # 1 m of wall
    max_lines: 100
    bridge_gap: 0.5            # m; below the 1.0 m passage of the corridor's glass doors
    fill_holes: true
    max_hole_cells: 50         # 0.125 m^2
  metrics:
    tolerance_cells: 1         # "within one cell" of a true surface
pipeline:
  # Glue between the stages (backend/pipeline.py, docs/pipeline.md).
  pose_odometry:
    # Noise of odometry read as poses from a log (CARMEN ODOM: no wheel rates to propagate). Engineering
    # estimates in the range of gmapping's srr/srt/str/stt 0.01-0.02 (thesis gmapping parameters).
    translation_variance: 0.01   # m^2 per m travelled
    rotation_variance: 0.01      # rad^2 per rad turned
    rotation_per_metre: 0.001    # rad^2 of yaw per m travelled
    translation_per_radian: 0.0  # m^2 of translation per rad turned (Thrun et al. 2005 sect. 5.4 alpha_2); 0 = none
                                 # (the earlier model; configs/slam_carmen_radar.yaml needs it, docs/backend.md)
    floor_variance: 1.0e-6       # m^2 / rad^2: keeps a standing robot's covariance invertible
    max_hold: 0.5                # s a query may extrapolate past the last pose (CARMEN ODOM ~ 10-40 Hz)
  redraw_every: 10               # keyframes between two map re-draws without a loop (engineering choice)
  batch_at_end: true             # batch LM over the final graph (DESIGN.md: iSAM2 online, batch LM offline)
  seed: 0                        # numpy Generator seed of the run (Doppler RANSAC, upsampler noise)
  # Where they run: thread (the worker, when keyframe_lag > 0), inline (the frame path: the two merged frames
  # after the candidate's, so its ICP, graph update and loop search are not timed on one frame) or auto = the
  # worker for a live pipeline (`live`, `run --pace`), whose frame path idles between radar frames, and
  # inline for a replay as fast as possible: there two busy threads share one GIL and the worker costs
  # ~15 % more CPU for the same bytes (docs/performance.md "Inline keyframes when replaying").
  keyframe_worker: auto
  # Keyframes whose graph update + loop search may still run on the worker thread (joined at a fixed
  # point, so results are identical to 0 = synchronous; docs/performance.md "keyframe worker").
  # 3: a long loop search no longer makes the next keyframe's frame wait at the join (measured on the
  # 200 s corridor, docs/performance.md "Frame path off the backend"); 1 joined before the next keyframe.
  keyframe_lag: 3

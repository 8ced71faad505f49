# drisf_node's parameters, every one with its default (use_sim_time aside: rclpy's own), except
# frames.camera: set here to camera_left_optical (the declared default is '').
#
#   ros2 run drisf_ros drisf_node --ros-args --params-file config/drisf_node.yaml
#   .venv/bin/drisf_node --ros-args --params-file config/drisf_node.yaml
#
# Installed as share/drisf_ros/config/drisf_node.yaml. Meanings, ranges and which ones change at
# runtime: docs/node.md ("Parameters"); `ros2 param describe /drisf_node <name>` too.
# The pipeline values (profile .. solver.ransac_hypotheses) are the 'balanced' profile's: a value
# here overrides the profile, so to run another profile set `profile` and delete the keys it
# should set. frames.camera is camera_left_optical, so /tf_static (base_link -> camera_left_optical)
# goes out at start and every dense output and object motion carries that frame: set it to your
# left optical frame; '' takes the left image's frame_id and sends /tf_static with the first set.
# test/ros/test_node_params_file.py checks the keys against drisf_ros.ros.params.PARAMETERS.
drisf_node:
  ros__parameters:
    # cues and solver budget together: fast, balanced (the default configuration) or accurate;
    # explicit options override it (set at start)
    profile: balanced
    # stereo cue provider; auto = psmnet on CUDA (or with prefer_accuracy), sgbm on CPU (set at
    # start)
    stereo: auto
    # optical-flow provider; auto = raft on CUDA, dis on CPU (set at start)
    flow: dis
    # sparse match provider (set at start)
    matches: "none"
    # instance provider; external takes masks from the input (set at start)
    instances: proposals
    proposals:
      # the proposals' RANSAC restarts (their ego motion and each candidate's) (set at start)
      ransac_restarts: 5
    # auto stereo picks psmnet even on CPU (slow) (set at start)
    prefer_accuracy: false
    # torch device: auto, cpu, cuda or cuda:N (set at start)
    device: auto
    # solver precision (set at start)
    dtype: float32
    # resize the images by this factor before processing (CPU-only vehicles: 0.5) (set at start)
    processing_scale: 1.0
    # where the next pair's cues compute while a pair solves: process (its own interpreter: both
    # cores really work), thread, or auto (process on the CPU, thread on CUDA) (set at start)
    cue_worker: auto
    # a pair that skipped sets (a node slower than its input) starts its flow search from the
    # static world's flow under a constant-velocity ego prediction (DIS) (set at start)
    motion_prior: true
    # a pair that skipped sets also measures its ego motion from SIFT matches and the t0 depth
    # (PnP): the flow search and the background's solve start from it, and it is the ego motion
    # where the dense solve fails (set at start)
    sparse_ego: true
    # the sparse ego motion's SIFT keypoints are detected on the images scaled by this (the fast
    # profile: 0.5, about a quarter of the cost; longer spans then lose accuracy) (set at start)
    sparse_ego_scale: 1.0
    # SGBM's left-right consistency check (off: ~40 % faster, slightly more outliers) (set at start)
    stereo_lr_check: true
    # DIS preset: ultrafast, fast or medium ('' = the provider's default, medium) (set at start)
    flow_preset: ''
    solver:
      # Gauss-Newton steps per instance (set at start)
      max_iterations: 20
      # extrapolate the slow IRLS crawl (SQUAREM); false = plain IRLS as in the paper (set at start)
      extrapolate: true
      # start the IRLS at this Charbonnier epsilon, /10 per stage down to 1e-5 (0 = off); the
      # stages share max_iterations; helps large inter-frame motion (set at start)
      continuation: 0.01
      # energies and RANSAC passes: auto (compiled CPU kernel where it serves, else eager torch),
      # fused or eager (set at start)
      kernel: auto
      # the background's points for RANSAC and Gauss-Newton, at most about this many on a regular
      # pixel grid (0 = all) (set at start)
      background_points: 40000
      # energy weights [photometric, rigid, flow] of objects (set at start)
      foreground_weights: [1.0, 1.0, 1.0]
      # energy weights [photometric, rigid, flow] of the background (set at start)
      background_weights: [1.0, 0.0, 0.0]
      # occlusion test threshold (px) (set at start)
      occlusion_threshold: 30.0
      # the reported covariance treats the errors of the pixels in one image block of this side
      # (px at 1242 px width) as correlated (cluster-robust sandwich; 0 = every pixel independent)
      # (set at start)
      covariance_block_px: 64.0
      # report an instance degenerate when its rotation standard deviation exceeds this (deg; 0 = no
      # such test) (set at start)
      max_rotation_sigma_deg: 10.0
      # fewest usable points to solve an instance (set at start)
      min_points: 50
      # RANSAC restarts per instance (set at start)
      ransac_restarts: 5
      # RANSAC hypotheses per restart (set at start)
      ransac_hypotheses: 128
    # process at most this many sets per second of stamp time (0 = no cap)
    rate_cap: 0.0
    sync:
      # input synchronisation: exact (ExactTime) or approximate (set at start)
      mode: exact
      # synchroniser queue per input (set at start)
      queue_size: 10
      # approximate sync: a set fires when max - min stamp < slop (s) (set at start)
      slop: 0.01
    # subscribe to left/image_rect/compressed and right/image_rect/compressed (CompressedImage) (set
    # at start)
    compressed: false
    # external instances: wait this long (s) for the mask of a set before processing it without
    instances_timeout: 0.2
    # largest accepted input (width x height), checked before allocation (set at start)
    max_pixels: 16777216
    # largest stamp gap (s) between consecutive input sets; a longer pause in the input resets the
    # pair (the node skipping sets it is too slow for never does)
    max_gap: 1.0
    # after a failed ego solve pair the next set with the same t0 (once)
    keep_t0_on_ego_failure: true
    frames:
      # frame_id of the dense outputs and object motions and the child of /tf_static (sent at start
      # when set); '' = the left image header's (sent with the first set). Declared default '';
      # this file sets it
      camera: camera_left_optical
      # odometry frame (REP-105)
      odom: odom
      # vehicle body frame (REP-105)
      base: base_link
    extrinsic:
      # position [x, y, z] (m) of the left camera optical frame in frames.base (/tf_static); a
      # change restarts odometry
      translation: [0.0, 0.0, 0.0]
      # orientation [qx, qy, qz, qw] of the left camera optical frame in frames.base (default:
      # optical -> body axes); a change restarts odometry
      rotation: [-0.5, 0.5, -0.5, 0.5]
    # ~/points keeps every n-th row and column
    points_stride: 1
    # torch intra-op threads of the worker; 0 = one less than the CPU count (at least 1), so the
    # executor keeps a core (set at start)
    torch_threads: 0
    # compute the next set's cues while a pair solves (the newest set waiting when the pair's
    # cues are done becomes the next t1); false: one set at a time
    overlap: true
    # sets waiting for the worker (the newest are kept) (set at start)
    queue_size: 1
    # at most one warning per kind every this many seconds
    log_throttle: 5.0

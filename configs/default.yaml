# colmap-rig options: every key with its default. Use with `colmap-rig refine IN OUT --config FILE`;
# command-line flags override the file. Unknown or duplicate keys are errors; relative paths are
# relative to this file. Loading this file gives exactly the built-in defaults (a test checks it).

mode: constrained            # constrained (CRO-BBA) | unconstrained (classic BBA) | fixed-rig
image_sigma_px: 1.0          # a-priori σ of an image coordinate, pixels (weights P = 1/σ²)
gauge: farthest              # free network: scale held along the baseline to the farthest frame | colmap

grouping:                    # at most one source; none = the rigs and frames already in the model
  rig_config: null           # COLMAP rig_configurator JSON (image prefixes, ref_sensor, cam_from_rig)
  frame_pattern: null        # regex with named groups `sensor` and `frame`, matched on whole image names
  frame_map: null            # CSV with columns image_name,sensor,frame[,rig]
  ref_sensor: null           # reference sensor label for frame_pattern / frame_map (default: most images)
  merge_cameras: false       # merge a sensor's per-image cameras into one (median intrinsics)

averaging:                   # initial relative orientations from the unconstrained model
  outlier_probability: 1.0e-6    # per-exposure false-rejection rate of the χ²₃-type outlier bound
  min_rotation_sigma_deg: 0.01   # floor of the robust angular scale
  min_translation_sigma: 0.001   # floor of the robust centre scale, relative to the lever-arm scale
  min_exposures: 5               # fewer exposures posed with the reference: reject none
  estimate_scale: true           # a rig config's lever arms fix the model-to-rig scale (false: model is metric)
  min_lever_arm_snr: 10.0        # averaged lever arm / its standard error, for a sensor to enter the scale
  max_scale_dispersion: 0.05     # refuse when the per-sensor scale ratios disagree by more

solver:                      # Levenberg–Marquardt, points eliminated by the Schur complement
  max_iterations: 100
  function_tolerance: 1.0e-10    # Gauss–Newton predicted relative decrease of the cost
  gradient_tolerance: 1.0e-10    # scaled gradient: max |J_jᵀr| / (‖J_j‖‖r‖)
  parameter_tolerance: 1.0e-10   # relative step: ‖D^½ δ‖ / ‖r‖ (D = diag JᵀJ)
  initial_lambda: 1.0e-4         # Marquardt damping λ·diag(JᵀJ)
  max_lambda: 1.0e+16            # no decrease found beyond this λ: failure
  min_diagonal: 1.0e-6           # floor of diag(JᵀJ) in the damping
  loss: trivial                  # trivial | huber | cauchy | soft_l1 (IRLS)
  loss_scale_px: 1.0             # robust loss scale, pixels
  dense_max_unknowns: 2000       # reduced systems up to this size: dense Cholesky; above: sparse
  rank_check_max_unknowns: 2000  # eigenvalue rank check of the reduced system at the solution up to this size
  rank_tolerance: 1.0e-10        # Jacobi-scaled eigenvalues below this × the largest count as deficient
  blas_threads: 1                # BLAS threads in the solver; null = numpy's default. The dense systems are
                                 # small: one thread was faster even on an idle 2-core machine, and OpenBLAS
                                 # threads spin-waiting for busy cores made 5 Cholesky factorisations 8.4 s instead of 0.11 s

statistics:                  # opt-in in the Python API; `colmap-rig refine` turns outlier_tests on
  outlier_tests: false       # exact redundancy numbers and a χ²₂ test per image point (report.json outliers)
  point_covariances: false   # 3×3 covariance of every point: precision summary in report.json (CLI: on)
  alpha: 0.001               # significance of that test
  reject_outliers: null      # remove image points whose statistic exceeds this and re-adjust (CLI --reject-outliers K)
  max_rejection_rounds: 5

sensors: {}                  # per sensor, by name (rig-config prefix / pattern label) or "camera <id>":
#  forward/:
#    refine: rotation                       # both | rotation | translation | none
#    image_sigma_px: 0.7                    # overrides the global σ for this sensor
#    prior_rotation_sigma_deg: [0.01, 0.01, 0.01]   # soft rig constraint about the initial value
#    prior_translation_sigma: [0.005, 0.005, 0.005] # model units

cameras: []                  # self-calibration, one entry per COLMAP camera id (or one entry `camera_id: all`):
#  - camera_id: 1
#    model: photogrammetric       # colmap (the model in the file) | photogrammetric (DBAT backward) | computer_vision
#    pixel_size_mm: 0.0031911     # or sensor_size_mm: [w, h]; required unless model: colmap
#    radial: 3                    # number of K terms (0..3)
#    tangential: 2                # P1, P2 (0 or 2)
#    affinity: before_distortion  # none | before_distortion (DBAT model 3) | after_distortion (model 4)
#    values: {focal_mm: 7.5}      # starting values (a calibration certificate); the rest from the COLMAP camera
#    priors: {focal_mm: [7.457, 0.002]}   # value and σ; intrinsics priors count as observations
#    refine: [focal, principal_point, radial, tangential, b1]   # COLMAP models: also any parameter name (k1, ...)
#    image_variant: {params: [focal, principal_point], groups: image, prior_sigma: {focal_mm: 0.01, principal_point_mm: 0.01}}
#                                 # groups: image | a regex on image names (named group `group`); or group_file: CSV image_name,group

control_points: null         # CSV: point3D_id or name, x,y,z,sx,sy,sz — σ 0 fixed, σ > 0 weighted, empty = axis free
check_points: null           # same format: not used in the adjustment, reported after it
marks: null                  # CSV image_name,point_name,u,v[,sigma_px]: image measurements of named points
exposure_priors: null        # CSV image_name,x,y,z,sx,sy,sz: GNSS antenna positions per image / exposure
database: null               # COLMAP database: its pose priors as exposure priors (instead of exposure_priors)
antenna_lever_arm: [0.0, 0.0, 0.0]   # GNSS antenna in the rig frame, control units
retriangulate: false         # triangulate every point robustly (outlier rays ignored) from the model's poses and
                             # intrinsics before adjusting: for stale points or points made with other intrinsics

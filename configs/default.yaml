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
  dense_max_unknowns: 6000       # reduced systems up to this size: dense Cholesky; above: sparse
  rank_check_max_unknowns: 2000  # eigenvalue rank check of the reduced system at the solution up to this size
  rank_tolerance: 1.0e-10        # Jacobi-scaled eigenvalues below this × the largest count as deficient
  blas_threads: 1                # BLAS threads in the solver; null = numpy's default. The dense systems are
                                 # small: one thread was faster even on an idle 2-core machine, and OpenBLAS
                                 # threads spin-waiting for busy cores made 5 Cholesky factorisations 8.4 s instead of 0.11 s

statistics:                  # opt-in in the Python API; `colmap-rig refine` turns outlier_tests on
  outlier_tests: false       # exact redundancy numbers and a χ²₂ test per image point (report.json outliers)
  alpha: 0.001               # significance of that test
  reject_outliers: null      # remove image points whose statistic exceeds this and re-adjust (CLI --reject-outliers K)
  max_rejection_rounds: 5

sensors: {}                  # per sensor, by name (rig-config prefix / pattern label) or "camera <id>":
#  forward/:
#    refine: rotation                       # both | rotation | translation | none
#    image_sigma_px: 0.7                    # overrides the global σ for this sensor
#    prior_rotation_sigma_deg: [0.01, 0.01, 0.01]   # soft rig constraint about the initial value
#    prior_translation_sigma: [0.005, 0.005, 0.005] # model units

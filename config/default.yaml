# knee_contact default configuration: the one source of defaults.
# SI units unless a key's name says mm or deg. A user file passed with --config
# (or a node's config_file parameter) is merged over this one and needs only the
# keys it changes; `contact.regions` in a user file replaces the regions as a whole.

geometry:
  femoral_mesh: null        # STL path (femoral component); null = built-in parametric implant
  tibial_mesh: null         # STL path (tibial insert); set both or neither
  mesh_units: mm            # mm or m, for the STL files
  # Where a mesh's own (CAD) frame puts the project's frame: the mesh's anterior and superior
  # directions [x, y, z] and the frame's origin in mesh coordinates, in mm (femur: on the flexion
  # axis midway between the condyles; insert: midway between the dish bottoms). null: the mesh
  # is in the project's frame already. knee-contact import-implant writes both.
  femoral_frame: null       # e.g. {anterior: [0, 1, 0], superior: [0, 0, 1], origin_mm: [0, 2.5, 31]}
  tibial_frame: null
  insert_feature_angle_deg: 30.0  # insert mesh normals are smoothed only across edges whose facets
                            # meet at less than this (docs/design.md, section 3); sharper edges stay creases
  implant:                  # the built-in parametric CR implant (docs/design.md, section 3)
    distal_radius_mm: 42.0            # sagittal J-curve, distal arc
    posterior_radius_mm: 20.0         # sagittal J-curve, posterior arc (its centre is the femoral origin)
    transition_flexion_deg: 15.0      # flexion at which contact passes from the distal to the posterior arc
    anterior_limit_deg: -40.0         # anterior end of the distal arc (as a flexion angle)
    posterior_limit_deg: 150.0        # posterior end of the posterior arc
    frontal_radius_mm: 22.0           # condyle radius in the frontal plane
    condyle_width_mm: 26.0            # medio-lateral width of each condyle's articular surface
    condyle_spacing_mm: 42.0          # distance between condyle (and dish) centres
    insert_sagittal_radius_mm: 80.0   # dish radius, sagittal
    insert_frontal_radius_mm: 27.0    # dish radius, frontal
    insert_ap_mm: 54.0                # insert size, anterior-posterior
    insert_ml_mm: 80.0                # insert size, medio-lateral
    insert_thickness_mm: 10.0         # below the dish bottoms (exported mesh only)
    mesh_step_mm: 0.5                 # triangle size of the exported meshes

contact:
  law: linear               # linear | nonlinear (docs/design.md, section 4)
  elastic_modulus_pa: 463.0e6   # UHMWPE (OpenSim JAM TKA model; docs/design.md, section 4)
  poisson_ratio: 0.46
  layer_thickness_mm: 6.0
  regions:                  # regular grids in the insert frame, projected onto the insert surface
    medial:  {x_mm: [-26.0, 26.0], z_mm: [-34.0, -8.0], cells: [100, 100]}
    lateral: {x_mm: [-26.0, 26.0], z_mm: [8.0, 34.0], cells: [100, 100]}
  angular_step_deg: 0.05    # resolution of the femoral radial-profile table
  quadrature: cell_x        # cell_x: pressure averaged over each cell along x (penetration
                            # linear across it); centroid: pressure at the centroid (classic)
  edge_share: 0.01          # edge contact: a region whose outermost ring of cells carries more than this
  edge_ring_cells: 1        # ... share of its normal force (ring this many cells wide) has its patch cut
                            # by its boundary: flagged in the EF answer, not fitted by a surrogate (1: never)
  wear_state_file: null     # a worn insert: the wear depths that `knee-contact wear --to-mc` wrote
                            # (DIR/wear_state.npz); null = unworn. A surrogate is bound to it.
  pose_limits:              # poses outside are refused
    x_mm: [-50.0, 50.0]
    y_mm: [-50.0, 100.0]
    flexion_deg: [-30.0, 150.0]
    z_mm: [-10.0, 10.0]           # medio-lateral translation (6-DOF poses)
    adduction_deg: [-10.0, 10.0]  # > 0: valgus for a right knee (knee_contact/pose.py)
    rotation_deg: [-30.0, 30.0]   # > 0: femur internal (tibia external) for a right knee

surrogate:
  # Design of experiments (docs/design.md, section 5): a Latin hypercube of `points` poses
  # (x_t, flexion), a static EF analysis at each of `loads_n`. The ranges cover the
  # default gait's motion (flexion 0-58 deg, AP -3.7..+0.9 mm) with a margin.
  x_range_mm: [-6.0, 3.0]
  flexion_range_deg: [-2.0, 62.0]
  loads_n: [10.0, 510.0, 1010.0, 1510.0, 2010.0, 2510.0, 3010.0]
  # Each condyle's F_y over its penetration d: hertz, the paper's k d^n (fields log_f, n, y_max);
  # log_quadratic, log F_y quadratic in log d through the approach at each of law_loads_n (fields
  # y_max, y_lo, y_mid, y_hi: name them in kriging.shared_length_scales; at least 5 loads), what
  # import-implant writes for a manufacturer's mesh pair (docs/design.md, section 5b).
  law: hertz
  law_loads_n: [300.0, 1500.0, 3000.0]
  points: 150               # design lhs: at least 30 (each condyle's fields are fitted on that many)
  seed: 2005
  workers: 0                # Dask worker processes of a local cluster; 0 = all cores; 1 = in this process
  scheduler: null           # tcp://HOST:PORT of a running Dask scheduler instead of a local cluster
  design: lhs               # lhs: the Latin hypercube above; adaptive: batches by Kriging variance (below)
  adaptive:
    initial_points: 16      # Latin hypercube to start from (seed `seed`; > the Kriging trend's terms)
    batch_points: 5         # points per batch, where the Kriging predictive variance is largest
    tolerance_fy_rel: 0.0075  # stop when the Kriging hold-out F_y rel RMS is at most this...
    max_analyses: 700       # ...or before the next batch would exceed this many static analyses (both condyles)
    candidates: 2048        # scrambled Halton candidates the batches are chosen from
    in_flight: 2            # batches computing at once: the older is fitted while the newer computes
    loads_n: [10.0, 1510.0, 3010.0]  # fewer loads per point, more points (the Hertz fit needs 3); null: loads_n
    compare_lhs: true       # also plain hypercubes of the same sizes, for learning_curve.png
  holdout_poses: 200        # random poses not in the design, to validate the fits
  holdout_seed: 7
  kriging:                  # quartic trend + Gaussian correlation, MLE length scales
    trend_degree: 4
    theta0: 1.0
    theta_bounds: [1.0e-3, 1.0e3]
    nugget: 1.0e-10         # relative to the process variance; ~0 interpolates
    starts: 4
    # Fields fitted with one theta by their joint likelihood, as DACE fits a multi-column
    # response; they then share the correlation exponentials when evaluated.
    shared_length_scales:
      - [log_f, n, y_max, ratio, arm]
  polyfourier:              # cubic polynomial + one Fourier harmonic per input
    poly_degree: 3
    harmonics: 1
    period: 2.0             # in scaled inputs (one period over the range), if not fitted
    fit_frequency: true     # choose each field's harmonic frequencies by leave-one-out error
    ridge: 1.0e-12
    transition: auto        # auto: per field, also fit two pieces joined smoothly across a transition
                            # line found by leave-one-out, kept if its leave-one-out error is lower; none
    piece_degree: 5         # polynomial degree of each piece
    piece_points_per_term: 2.0  # a piece's degree: the highest with this many points per term on its side

surrogate6:
  # The six-DOF surrogate (build-surrogate --dof 6; docs/design.md, section 5b): per condyle,
  # F_y = k (y_max - y_c)^n along the condyle's approach y_c, and the other wrench components
  # through ratio and arm fields, over the condyle's position (x_c, z_c), flexion and rotation.
  # The box covers the default 3D cycle (x_t -3.7..0.7 mm, z_t -0.55..0.05 mm, adduction
  # -0.14..0.29 deg, rotation -4.8..1.0 deg) with a margin; outside it answers are flagged.
  x_range_mm: [-6.0, 3.0]
  z_range_mm: [-1.5, 1.5]
  flexion_range_deg: [-2.0, 62.0]
  adduction_range_deg: [-1.0, 1.0]
  rotation_range_deg: [-7.0, 3.0]
  loads_n: [10.0, 680.0, 1350.0, 2020.0]  # per condyle
  points: 400               # design lhs: Latin hypercube over (x_t, z_t, flexion, adduction, rotation)
  seed: 2006
  design: adaptive          # adaptive: per condyle, batches (below); lhs: `points` poses at once. Adaptive
                            # by default: an LHS of 400 poses (3200 analyses) gave 3.0/4.1 % hold-out F_y
  adaptive:
    initial_points: 160     # Latin hypercube to start from, per condyle (> the trend's 126 terms)
    batch_points: 40        # points per batch, per condyle
    tolerance_fy_rel: 0.015 # a condyle stops when its hold-out F_y rel RMS is at most this...
    max_analyses: 5000      # ...or when the next batch would exceed this many (both condyles)
    candidates: 4096        # scrambled Halton candidates the batches are chosen from
    loads_n: [10.0, 1010.0, 2020.0]  # loads per point (per condyle)
    refit_growth: 1.5       # maximise the likelihood again when the points grew by this factor
    compare_lhs: false      # true: also plain hypercubes of the same sizes, for learning_curve.png (2.5x the analyses)
  holdout_poses: 500        # random poses of the whole box (adduction too), one load per condyle
  holdout_seed: 8
  kriging:                  # quartic trend + Gaussian correlation; a condyle's fields share theta
    trend_degree: 4
    theta0: 1.0
    theta_bounds: [1.0e-3, 1.0e3]
    nugget: 1.0e-10
    starts: 4
  polyfourier:              # two quartic pieces joined across a line in (C_x, flexion), chosen by
    poly_degree: 2          # leave-one-out per field; the global form (quadratic + one harmonic in
    harmonics: 1            # C_x and in flexion) kept where its leave-one-out error is lower
    period: 2.0
    fit_frequency: true
    ridge: 1.0e-12
    transition: auto
    piece_degree: 4
    piece_points_per_term: 1.5  # quartic pieces on both sides (2 left the low-flexion one cubic:
                                # hold-out F_y 2.5/2.1 % against 1.7/1.2 %, docs/design.md 5b)

dynamics:
  # One gait cycle of the femoral component on the fixed insert (docs/design.md, section 6):
  #   m x'' = F_x,contact + F_x,applied(t) - k_ap (x - x_neutral) - c_x x'
  #   m y'' = F_y,contact - F_axial(t) - c_y y'
  # with z_r(t) prescribed. Identical for every contact backend.
  gait_file: null               # .csv, .mot or .sto (time_s|time_ms|percent, flexion_deg, axial_n, ap_n, ...;
                                #   see docs/design.md, section 6); null = built-in
  gait_loads_file: null         # a second file whose columns join gait_file's (a JointReaction .sto beside an
                                #   inverse-kinematics .mot)
  gait_columns: {}              # role: column, e.g. {flexion: knee_angle_r, axial: -knee_r_on_tibia_r_in_tibia_r_fy,
                                #   ap: knee_r_on_tibia_r_in_tibia_r_fx}; -COLUMN negates, a number is a constant (SI)
  gait_close: none              # none: a CSV whose last row (the cycle's end) differs from its first is
                                # refused; blend: the difference is blended out over the cycle's last
  gait_close_fraction: 0.1      # ... this fraction, with a smooth (C2) step, and a note says how large it was
  cycle_s: 1.0                  # cycle length for the built-in gait or a percent-based CSV
  control: force                # force: flexion prescribed, AP force and IE torque applied (ISO 14243-1 manner);
                                #   displacement: flexion, AP translation (ap_mm) and IE rotation (ie_deg)
                                #   prescribed, the AP force and IE torque they need are outputs (ISO 14243-3
                                #   manner; the built-in curves without a gait file)
  mass_kg: 5.0                  # effective mass moving with the femoral component
  ap_stiffness_n_per_mm: 30.0   # soft-tissue restraint in AP, as knee wear simulators use
  ap_neutral_mm: 0.0            # x_t at which the restraint is relaxed
  damping_x_ns_per_m: 1000.0    # viscous damping on x_t: c/(2 sqrt(k m)) = 0.68-0.89 in stance (AP spring
                                # plus the dish's restoring 3-8e4 N/m at 2-2.6 kN), 1.29 with the spring alone
  damping_y_ns_per_m: 10000.0   # viscous damping on y_t: 0.32-0.40 of critical at peak contact stiffness
                                # (3.1-4.8e7 N/m at 2-2.6 kN)
  # Six DOF (simulate --dof 6): a force-controlled knee-simulator cycle in the manner of ISO 14243-1.
  # Flexion prescribed; axial force, AP force and IE torque applied; x, y, z, adduction and rotation free:
  #   m x'' = F_x + F_ap(t) - k_ap (x - x_0) - c_x x'     I_a a'' = (M + M_axial) . e_a          - c_a a'
  #   m y'' = F_y - F_axial(t)             - c_y y'     I_r r'' = (M + M_axial) . e_y + T(t) - k_ie r - c_r r'
  #   m z'' = F_z                          - c_z z'     (e_a: the floating axis; M, M_axial about the femoral origin;
  #   the loads' lines are fixed in the insert medio-laterally: M_axial = (F_axial (z_off - z_t), -z_t F_ap, 0))
  dof: 3                        # 3: the planar cycle above; 6: the 3D cycle
  axial_offset_medial_fraction: 0.07  # the axial load line passes this fraction of the insert's width medial (< 0: lateral)
                                #   of the insert's centre (ISO 14243-1:2009 / 14243-3:2014: 0.07 w +- 0.01 w)
  axial_tilt_deg: 0.0           # the axial load's line tilted in the frontal plane (+: its top lateral, as the
                                #   shaft of a femoral component mounted in valgus); six DOF, load-line gaits
  insert_width_mm: null         # the insert's medio-lateral width w; null = from the geometry (80 mm default)
  ie_stiffness_nm_per_deg: 0.6  # soft-tissue restraint in IE rotation (ISO 14243-1:2002's linear 0.6 N m/deg,
                                #   beside its 30 N/mm in AP; see docs/design.md on the 2009 edition's)
  ie_neutral_deg: 0.0           # the IE restraint's neutral rotation (+ femur internal), as ap_neutral_mm in AP
  damping_z_ns_per_m: 1000.0    # viscous damping on z_t, as on x_t
  inertia_adduction_kgm2: 0.01  # effective rotational inertia of the femoral component and fixture
  inertia_rotation_kgm2: 0.01
  damping_adduction_nms_per_rad: 10.0  # 0.37 of critical at the condyles' tilt stiffness (~1.8e4 N m/rad)
  damping_rotation_nms_per_rad: 1.0    # 0.85 of critical against the IE restraint alone (34 N m/rad)
  atol_rad: 1.0e-7              # absolute tolerance on adduction and rotation
  atol_rad_per_s: 1.0e-4        # ... and on their rates
  method: LSODA                 # LSODA (odeint: BDF when stiff, Adams otherwise) | BDF | Radau (solve_ivp)
  rtol: 1.0e-6
  atol_m: 1.0e-9                # absolute tolerance on x_t, y_t
  atol_m_per_s: 1.0e-6          # absolute tolerance on their velocities
  max_step_s: 0.01
  output_step_s: 0.001          # fixed output grid of the recorded trajectory

wear:
  # Archard wear on the EF grid (docs/design.md, section 6b): depth rate k p |v_s| per element.
  law: archard              # archard: k constant; cross_shear: k from each element's cross-shear ratio
  k_mm3_per_nm: 3.5e-6      # wear factor, conventional UHMWPE on CoCr, multidirectional pin-on-disc
                            # (Saikko 2017, Polymer Testing: docs/design.md, section 6b)
  cross_shear_k: null       # law cross_shear: [[cs, k_mm3_per_nm], ...], cs ascending in [0, 0.5]
  to_mc: 5.0                # surface evolution: million cycles simulated (knee-contact wear --to-mc)
  step_mc: [0.25]           # steps in million cycles between geometry updates; the last repeats
                            # (a variable step: e.g. [0.05, 0.1, 0.1, 0.25]; docs/design.md, 6b)

ros:
  service: /knee_contact/compute_loads   # the contact node's ComputeLoads service
  service6: /knee_contact/compute_wrench # its six-DOF ComputeWrench service (EF backend)
  model_topic: /knee_contact/model       # latched ContactModel: what the contact node serves
  contact_mode: model           # dynamics_node: 'model' builds the served model in its own process
                                # (no round trip per evaluation); 'service' asks for every evaluation
  max_batch: 5000               # poses per request; larger requests are refused
  service_timeout_s: 10.0       # how long the dynamics node waits for one answer
  service_retry_s: 60.0         # how long it keeps re-sending an unanswered request (restarts)
  startup_timeout_s: 30.0       # how long a node waits for its peers to appear

# intphys parameters. Read as YAML 1.2 (as DVC does) by intphys.config.load_params,
# which refuses unknown keys, wrong types and impossible values before any work.
# Lengths are in the paper's scene units (those of its supplementary table); times in s.

# The size the whole pipeline runs at: tiny (CI, minutes), default (a 2-core CPU,
# meaningful results), paper (500 trajectories x 300 frames per scene, for a GPU).
scale: default
seed: 0

scales:
  tiny:
    settings: [Env1, Extrapolate]   # which settings of the scene table are simulated
    trajectories_per_setting: 2
    frames_per_trajectory: 12
    frame_dt_s: 0.1
    particle_count_scale: 0.08      # x the table's particle counts (spacing grows to fill the same volume)
  default:
    settings: [Env1, Env2, Env3, Env4, Extrapolate]
    trajectories_per_setting: 8
    frames_per_trajectory: 60
    frame_dt_s: 0.08333333333333333
    particle_count_scale: 0.25
  paper:
    settings: [Env1, Env2, Env3, Env4, Extrapolate]
    trajectories_per_setting: 100   # 5 settings x 100 = the paper's 500 trajectories per scene
    frames_per_trajectory: 300
    frame_dt_s: 0.016666666666666666
    particle_count_scale: 1.0

units:
  # The paper gives the robot's action ranges in cm; 25 cm per unit makes its
  # point-sampling regions (55 cm and 63 cm cubes) cover the containers of its table.
  cm_per_unit: 25.0
  gravity_units_per_s2: 9.81        # FleX's default gravity in scene units

split:
  train_fraction: 0.8               # of each Env1-Env4 setting; the rest is test; Extrapolate is test only

scenes:
  FluidPour:
    particle_spacing: 0.033         # fluid rest spacing at particle_count_scale 1
    robot_origin_cm: [-10.41, -10.5, 0.0]  # robot-frame point at the world origin (robot y is height)
    container_centre_xy: [0.4, 0.0] # the receiving container, ahead of the cup's lip
    domain_min: [-2.4, -1.6, 0.0]   # simulation box; z = 0 is the table top
    domain_max: [2.4, 1.6, 4.4]
    table_size_xy: [4.8, 3.2]
    settle_s: 0.4
    settings:                       # the paper's supplementary table (X2 Y2 Z2 cup; X1 Y1 Z1 container)
      Env1: {cup_size_xyz: [0.53, 0.53, 1.24], container_size_xyz: [1.35, 1.35, 0.74], water_particles: 5125}
      Env2: {cup_size_xyz: [0.53, 0.81, 1.24], container_size_xyz: [1.35, 1.35, 0.74], water_particles: 5125}
      Env3: {cup_size_xyz: [0.81, 0.53, 1.24], container_size_xyz: [1.35, 1.35, 0.74], water_particles: 6125}
      Env4: {cup_size_xyz: [0.81, 0.81, 1.24], container_size_xyz: [1.35, 1.35, 0.74], water_particles: 5375}
      Extrapolate: {cup_size_xyz: [0.81, 0.81, 1.24], container_size_xyz: [1.35, 1.35, 0.74], water_particles: 7625}
    actions:                        # the cup's pouring lip: ranges of the paper's robot action table (cm, robot frame)
      cup_x_cm: [-29.11, -12.66]
      cup_y_cm: [42.0, 60.0]
      cup_z_cm: [-7.78, 7.78]
      tilt_deg: [0.0, 115.0]        # tilt about world y through the lip, towards +x
      tilt_segment_s: [0.5, 1.0]    # duration of one tilt forward or back
  FluidCubeShake:
    particle_spacing: 0.055
    robot_origin_cm: [19.5, 0.0, -0.25]
    domain_min: [-1.8, -1.8, 0.0]
    domain_max: [1.8, 1.8, 1.8]
    table_size_xy: [3.6, 3.6]
    settle_s: 0.5
    container_height: 1.0           # Z1; not in the paper's table
    cube_size: 0.3
    cube_density_ratio: 0.5         # cube / water density: cubes float
    settings:
      Env1: {container_size_xy: [0.88, 0.88], cubes: 1, water_particles: 2173}
      Env2: {container_size_xy: [0.88, 1.32], cubes: 1, water_particles: 3322}
      Env3: {container_size_xy: [1.32, 0.88], cubes: 2, water_particles: 3322}
      Env4: {container_size_xy: [1.32, 1.32], cubes: 2, water_particles: 4858}
      Extrapolate: {container_size_xy: [1.32, 1.32], cubes: 3, water_particles: 4983}
    actions:                        # container centre ranges as the paper's table (cm, robot frame)
      container_x_cm: [-3.25, 42.25]
      container_y_cm: [19.25, 19.25]
      container_z_cm: [-24.5, 24.0]
      segment_s: [0.35, 0.8]        # duration of one smooth move between random waypoints
      max_step_cm: 10.0             # largest distance between consecutive waypoints
  GranularPush:
    particle_spacing: 0.05
    domain_min: [-2.5, -2.5, 0.0]
    domain_max: [2.5, 2.5, 2.2]
    table_size_xy: [5.0, 5.0]
    settle_s: 1.2
    pile_region_xy: [-0.4, 0.4, -0.4, 0.4]   # random initial centre of the pile
    pile_aspect: 1.6                # height / width of the column that collapses into the pile
    pusher_size_xyz: [0.6, 0.06, 0.4]        # width across the push, thickness, height
    pusher_width_scale: 1.0         # the paper's wider-pusher test uses 2 and 5
    settings:
      Env1: {granular_particles: 2197}
      Env2: {granular_particles: 4032}
      Env3: {granular_particles: 5832}
      Env4: {granular_particles: 9261}
      Extrapolate: {granular_particles: 12167}
    actions:
      push_region_xy: [-2.0, 2.0, -2.0, 2.0]  # starts and ends of pushes; within the table
      push_length: [0.6, 1.4]
      speed_units_per_s: 1.0
      lift_height: 0.15             # clearance above the initial column while travelling
      travel_s: 0.6                 # lift, travel to the next start, lower

simulate:
  arch: cpu                         # cpu | gpu
  workers: 2                        # processes, one trajectory each at a time
  threads_per_worker: 1             # results are bit-identical for any thread count
  wall_thickness: 0.03
  shape_point_spacing: 0.08         # points sampled on shape surfaces (the dynamics model's known states)
  table_point_spacing: 0.2
  solver:
    iterations: 2                   # constraint iterations per substep (density error < 1% on average, README)
    kernel_radius_spacings: 1.7     # SPH support h
    lambda_relaxation: 0.01         # PBF eq. 11 epsilon, relative to the rest stiffness
    scorr_k: 0.001                  # artificial pressure (PBF eq. 13), relative to the rest lambda
    scorr_dq: 0.2                   # in multiples of h
    scorr_n: 4
    xsph_viscosity: 0.05
    cohesion: 0.02                  # peak cohesion acceleration, in multiples of gravity
    solid_density_scale: 1.0        # weight of rigid/granular particles in the fluid density
    contact_distance_spacings: 1.0
    friction_static: 0.75           # particle-particle, granular and rigid
    friction_kinetic: 0.6
    shape_friction_static: 0.75     # against shapes and the table, granular and rigid
    shape_friction_kinetic: 0.6
    sor: 1.5                        # over-relaxation of averaged contact corrections
    cfl: 0.5                        # substep = cfl * spacing / max speed
    max_speed_units_per_s: 6.0
    damping_per_s: 0.0

render:
  workers: 2                        # processes, one trajectory each at a time (one GL context each)
  threads_per_worker: 1             # llvmpipe threads per worker (LP_NUM_THREADS)
  views: 6
  image_size: {tiny: 48, default: 64, paper: 128}   # square, pixels
  cameras:                          # a ring around the table, looking at target; heights alternate
    FluidPour: {target: [-0.2, 0.0, 1.25], radius: 4.6, heights: [2.6, 4.0], azimuth_offset_deg: 15.0, fov_y_deg: 45.0}
    FluidCubeShake: {target: [0.0, 0.0, 0.3], radius: 2.6, heights: [3.2, 4.4], azimuth_offset_deg: 15.0, fov_y_deg: 45.0}
    GranularPush: {target: [0.0, 0.0, 0.0], radius: 3.5, heights: [2.8, 3.8], azimuth_offset_deg: 15.0, fov_y_deg: 45.0}
  appearance:                       # sRGB; hues far apart, so the colour prior separates them
    background_rgb: [25, 25, 30]
    table_rgb: [190, 190, 185]      # near grey: no colour range holds it
    fluid_rgb: [40, 110, 230]       # blue
    granular_rgb: [222, 140, 50]    # sand orange
    shape_rgb: [150, 70, 200]       # violet: cups, containers, the pusher
    cube_rgb: [[220, 40, 40], [50, 190, 60], [235, 215, 40]]   # red, green; yellow only in Extrapolate
    ambient: 0.35
    key_light: 3.0
    fill_light: 1.0
    fluid_surface: {cell_spacings: 0.5, smoothing_spacings: 0.4, level: 0.3}   # a lone drop: radius 0.62 spacings, its volume
    granular_radius_spacings: 0.5
    sphere_subdivisions: 0          # 20-triangle grains: 4x fewer triangles than 1, same masks
    shape_opacity: {FluidPour: 0.3, FluidCubeShake: 1.0, GranularPush: 1.0}   # glass cups: the water inside them is seen
    supersampling: {FluidPour: 1, FluidCubeShake: 1, GranularPush: 3}   # odd s: s x s samples per colour pixel (anti-
                                    #   aliasing, as FleX's 8x multisampling), labels at the centre sample; GranularPush
                                    #   3 since 2026-12-24 (its MSE target); 3 on FluidCubeShake costs a cube's points
                                    #   and its rollout cells (README, the renderer)
  colour_prior:                     # OpenCV HSV (hue 0-179); a lower hue bound above the upper wraps
    fluid: {hue: [95, 125], saturation: [80, 255], value: [40, 255]}
    granular: {hue: [8, 21], saturation: [80, 255], value: [40, 255]}
    shapes: {hue: [128, 150], saturation: [15, 255], value: [40, 255]}   # 15: glass over the table is pale
    cubes:
      - {hue: [170, 6], saturation: [100, 255], value: [40, 255]}
      - {hue: [45, 80], saturation: [80, 255], value: [40, 255]}
      - {hue: [24, 38], saturation: [80, 255], value: [40, 255]}
  preview:
    trajectory: 0
    frames: 4                       # rows of the rgb | mask | segmentation grid
    gif_fps: 10.0

perception:
  device: auto                      # auto | cpu | cuda; resolved once at the start
  threads: 2
  input_views: [0, 1, 3, 4]         # conditioned on; views 2 and 5 (one low, one high) are the targets
  encoder_weights: ""               # a local ResNet-34 state dict; empty: random initialisation
  bounds:                           # xmin xmax ymin ymax zmin zmax: near and far planes of every ray;
                                    # zmin well below the table top, so a ray that meets the table ends inside
    FluidPour: [-2.4, 2.4, -1.6, 1.6, -0.3, 3.6]
    FluidCubeShake: [-1.8, 1.8, -1.8, 1.8, -0.3, 1.4]
    GranularPush: [-2.5, 2.5, -2.5, 2.5, -0.3, 1.0]
  mask_carving:                     # the masks' visual hull zeroes density above the table (measured per scene)
    FluidPour: true
    FluidCubeShake: false
    GranularPush: false
  pe_frequencies: 6                 # pixelNeRF's positional encoding
  pe_scale: 1.0
  view_frame: false                 # also encode each point in every input view's camera frame (pixelNeRF), README
  ssim_patch: 12                    # pixels a side of the patch SSIM loss's patches (sizes.<scale>.ssim_weight)
  lr_factor: 0.2                    # reduce by 80% ...
  lr_patience: 3                    # ... after 3 validation checks without improvement (36 tried: README)
  label_loss_weight: 0.05
  foreground_fraction: 0.5
  val_frame_stride: 10
  sizes:                            # Adam as the paper (1e-4 at paper scale); x0.2 after 3 stalled checks;
                                    # compute_dtype auto: bfloat16 where the device multiplies it in hardware
                                    # (AMX, AVX-512 BF16, a GPU), float32 elsewhere (emulated bfloat16: 12x slower)
    tiny: {width: 32, blocks: 2, combine_block: 1, steps: 75, batch_frames: 1, rays_per_frame: 128, samples_per_ray: 16, fine_samples_per_ray: 8, learning_rate: 1.0e-3,
           val_every: 25, checkpoint_every: 25, eval_frames_per_trajectory: 1, compute_dtype: float32,
           ssim_weight: 0.0, ssim_patches: 0}
    default: {width: 96, blocks: 4, combine_block: 2, steps: 1800, batch_frames: 2, rays_per_frame: 256, samples_per_ray: 32, fine_samples_per_ray: 0, learning_rate: 5.0e-4,
              val_every: 50, checkpoint_every: 50, eval_frames_per_trajectory: 2, compute_dtype: auto,
              ssim_weight: 0.0, ssim_patches: 0}
    paper: {width: 512, blocks: 5, combine_block: 3, steps: 200000, batch_frames: 4, rays_per_frame: 256, samples_per_ray: 64, fine_samples_per_ray: 64, learning_rate: 1.0e-4,
            val_every: 1000, checkpoint_every: 1000, eval_frames_per_trajectory: 10, compute_dtype: float32,
            ssim_weight: 0.0, ssim_patches: 0}

points:
  workers: 2
  threads_per_worker: 1
  occupancy_threshold:              # 1 - exp(-sigma delta) of a kept cell (paper: 0.99); lower where the
    FluidPour: {tiny: 0.3, default: 0.3, paper: 0.99}       #   field fades: FluidPour's pool behind glass (of
    FluidCubeShake: {tiny: 0.3, default: 0.5, paper: 0.99}  #   0.3, 0.5 on the training split), GranularPush's
    GranularPush: {tiny: 0.3, default: 0.3, paper: 0.99}    #   pile top (of 0.3, 0.4, 0.5); README
  cube_threshold: {tiny: 0.3, default: 0.4, paper: 0.99}  # cube cells' bar instead (scenes with cubes; README)
  coarse_factor: 2                  # blocks of 2^3 cells queried first; 1: no coarse pass
  coarse_occupancy: 0.5             # blocks denser than this or a keep bar, if lower (and their
                                    #   neighbours), are queried in full
  min_points: 8                     # per object, after farthest point sampling
  chunk: 16384                      # points per query of the field
  cube_labels: masks                # which cube a cube cell is: head (the field's label head) | masks (the
                                    #   input views' colour-prior masks vote; the head never saw a third cube)
  cube_vote_dilation: 0             # pixels the cubes' masks grow by (into no other cube) before the vote; 1
                                    #   with anti-aliased renders, whose masks lose the cubes' blended edges (README)
  regions:                          # xmin xmax ymin ymax zmin zmax of the grid: where water, cubes, grains go
    FluidPour: [-2.1, 2.4, -0.9, 0.9, 0.0, 3.3]
    FluidCubeShake: [-1.5, 1.5, -1.5, 1.5, 0.0, 1.2]
    GranularPush: [-2.0, 2.0, -2.0, 2.0, 0.0, 0.8]
  grid:                             # cells along x y z (paper: 40^3, 40^3, 70^3)
    FluidPour: {tiny: [18, 8, 14], default: [90, 36, 66], paper: [40, 40, 40]}
    FluidCubeShake: {tiny: [16, 16, 8], default: [50, 50, 20], paper: [40, 40, 40]}
    GranularPush: {tiny: [20, 20, 6], default: [66, 66, 14], paper: [70, 70, 70]}
  fps_ratio:                        # share of each object's occupied cells kept (paper: ~5%, 10%, 10%)
    FluidPour: {tiny: 0.3, default: 0.1, paper: 0.05}
    FluidCubeShake: {tiny: 0.3, default: 0.1, paper: 0.1}
    GranularPush: {tiny: 0.3, default: 0.1, paper: 0.1}
  preview:
    trajectory: 0
    frames: 4

dynamics:
  device: auto                      # auto | cpu | cuda; resolved once at the start
  threads: 2
  supervision: points               # points: the paper's (extracted points, Chamfer) | particles: DPI-Net's upper bound
  history: 3                        # n_s past displacements of the shapes' points
  hidden: 150                       # encoders, propagators, predictor (paper: 150)
  propagation_steps: 3              # L of Algorithm 1 (3 followed the shaken container better than 2, README)
  rollout_steps: 2                  # training rollouts, each prediction fed back (paper: 2)
  rotation_augment:                 # each training window turned about the vertical axis; chosen per
    FluidPour: false                #   scene by the validation Chamfer (README)
    FluidCubeShake: true
    GranularPush: true
  radius:                           # neighbour radius delta, for 20-30 neighbours (paper: 0.2, 0.15, 0.15)
    FluidPour: {tiny: 0.4, default: 0.2, paper: 0.2}
    FluidCubeShake: {tiny: 0.35, default: 0.22, paper: 0.15}
    GranularPush: {tiny: 0.35, default: 0.22, paper: 0.15}
  spacing_d_min:                    # spacing loss threshold (paper: 0.08 at its point density)
    FluidPour: {tiny: 0.1, default: 0.08, paper: 0.08}
    FluidCubeShake: {tiny: 0.1, default: 0.08, paper: 0.08}
    GranularPush: {tiny: 0.1, default: 0.08, paper: 0.08}
  spacing_weight: 10.0              # sigma (paper: 10)
  spacing_reduction:                # sum over an object's points (the paper's L_s) or mean (/ their count, the
    FluidPour: {tiny: sum, default: sum, paper: sum}         #   Chamfer's scale: GranularPush's summed term came as
    FluidCubeShake: {tiny: sum, default: sum, paper: sum}    #   spikes that slowed Adam; mean won its validation and
    GranularPush: {tiny: mean, default: mean, paper: sum}    #   every test trajectory; README, "the spacing loss")
  centroid_weight:                  # |mean of an object's predicted points - mean of its next extracted points|^2,
    FluidPour: {tiny: 0.0, default: 0.0, paper: 0.0}         # weighted per object (0: the paper's loss; README:
    FluidCubeShake: {tiny: 10.0, default: 10.0, paper: 0.0}  # the shaken water followed its container only in part;
                                    #   default chosen of 3, 10, 30, 100 by validation)
    GranularPush: {tiny: 0.0, default: 0.0, paper: 0.0}
  shape_spacing: {tiny: 0.1, default: 0.1, paper: 0.0}   # shapes' points in the graph, one per cell (0: all; README)
  frame_average:                    # rollout steps averaged over this many turns about the vertical axis (1: none;
    FluidPour: {tiny: 1, default: 1, paper: 1}               #   rollouts only, training unchanged; GranularPush's
    FluidCubeShake: {tiny: 4, default: 4, paper: 1}          #   by its validation rollouts of 1, 2, 4; FluidCube-
    GranularPush: {tiny: 4, default: 2, paper: 1}            #   Shake's kept at 4 against its validation: README)
  rollout_dtype:                    # precision of the rollouts' products (bfloat16: steps 1.1-3x faster where
    FluidPour: {tiny: float32, default: float32, paper: float32}  #   the CPU has AMX, the same Chamfer to 3 digits,
    FluidCubeShake: {tiny: auto, default: auto, paper: float32}   #   README; auto: as perception's compute_dtype,
    GranularPush: {tiny: auto, default: auto, paper: float32}     #   for the CPU, where rollouts run); training float32
  domain_clamp: true                # rollouts keep object points inside the simulation box (the table top and
                                    #   walls); rollouts only, training unchanged (README)
  shape_walls:                      # rollouts keep object points off the shapes' walls (a cube kept in its
    FluidPour: true                 #   container, water in its cup); rollouts only; the validation rollouts
    FluidCubeShake: true            #   gain on FluidPour and FluidCubeShake, not on GranularPush (on since
    GranularPush: false             #   2026-12-24; README, "Shape walls")
  base_motion:                      # none: the network predicts each object point's whole step (the paper's);
    FluidPour: {tiny: none, default: none, paper: none}      #   nearest_shape: it corrects the known step of the
    FluidCubeShake: {tiny: nearest_shape, default: nearest_shape, paper: none} #   shape point nearest it (README)
    GranularPush: {tiny: none, default: none, paper: none}
  particle_history: {tiny: none, default: none, paper: none}  # supervision: particles only: none (zero, as
                                    #   ours: stable) or tracked (their own past displacements, DPI-Net's:
                                    #   diverged on FluidPour at 1/12 s a frame; README)
  particle_noise: {tiny: 0.005, default: 0.005, paper: 0.003}  # particle_history: tracked only: a random walk of
                                    #   this std on each window's first positions and history (GNS's noise)
  lr_factor: 0.2                    # reduce by 80% ...
  lr_patience: 3                    # ... after 3 validation checks without improvement
  sizes:
    tiny: {epochs: {FluidPour: 2, FluidCubeShake: 2, GranularPush: 2}, batch_size: 2,
           learning_rate: {FluidPour: 1.0e-3, FluidCubeShake: 1.0e-3, GranularPush: 1.0e-3},
           window_stride: 1, val_every: 10, checkpoint_every: 10,
           val_trajectories_per_setting: 0}   # tiny: one training trajectory per setting
    default: {epochs: {FluidPour: 4, FluidCubeShake: 3, GranularPush: 10}, batch_size: 4,
              learning_rate: {FluidPour: 2.5e-4, FluidCubeShake: 2.5e-4, GranularPush: 5.0e-4},  # FluidPour's
                                    #   and FluidCubeShake's by their validation rollouts with two seeds (README)
              window_stride: 1, val_every: 250, checkpoint_every: 50,
              val_trajectories_per_setting: 1}  # GranularPush 10, not 20, since its spacing loss is a mean:
                                    #   the same rollouts and validation in half the time (README)
    paper: {epochs: {FluidPour: 20, FluidCubeShake: 30, GranularPush: 40}, batch_size: 4,
            learning_rate: {FluidPour: 1.0e-4, FluidCubeShake: 1.0e-4, GranularPush: 1.0e-4},
            window_stride: 1, val_every: 2000, checkpoint_every: 2000,
            val_trajectories_per_setting: 5}
  preview:
    trajectory: 0
    gif_fps: 10.0

baselines:                          # NeRF-dy and the GQN-like autoencoder (README: what was followed, what chosen)
  device: auto
  threads: 2
  encoder_channels: [32, 64, 128, 128]   # per-view CNN (rgb + one-hot colour-prior mask), stride 2 each
  dynamics_hidden: 256              # latent dynamics MLP
  lr_factor: 0.2                    # reduce by 80% ...
  lr_patience: 3                    # ... after 3 validation checks without improvement
  sizes:                            # representation: same frames x rays x samples per step as perception
    tiny: {latent: 32, nerf_width: 32, nerf_blocks: 2, steps: 75, batch_frames: 1, rays_per_frame: 128, samples_per_ray: 16,
           learning_rate: 5.0e-4, dynamics_steps: 100, dynamics_batch: 8, dynamics_rollout_steps: 2,
           dynamics_learning_rate: 1.0e-3, val_every: 25, checkpoint_every: 25}
    default: {latent: 128, nerf_width: 96, nerf_blocks: 4, steps: 1800, batch_frames: 2, rays_per_frame: 256, samples_per_ray: 32,
              learning_rate: 5.0e-4, dynamics_steps: 3000, dynamics_batch: 32, dynamics_rollout_steps: 5,
              dynamics_learning_rate: 1.0e-3, val_every: 50, checkpoint_every: 100}
    paper: {latent: 256, nerf_width: 512, nerf_blocks: 5, steps: 200000, batch_frames: 4, rays_per_frame: 256, samples_per_ray: 64,
            learning_rate: 1.0e-4, dynamics_steps: 100000, dynamics_batch: 32, dynamics_rollout_steps: 10,
            dynamics_learning_rate: 1.0e-4, val_every: 1000, checkpoint_every: 1000}

evaluate:
  wide_pusher:                      # GranularPush again with a wider pusher; the model trained on the normal one
    width_scales: [2.0, 5.0]        # the paper's 2x and 5x
    trajectories: {tiny: 1, default: 4, paper: 20}
  gif_fps: 10.0
  gif_trajectory: 0

upper_bound:                        # the correspondence upper bound (DPI-Net's setting: the simulator's particles,
  scenes: []                        #   tracked, MSE loss) trained beside ours for these scenes, each compared with
                                    #   ours in reports/upper_bound/<Scene>.md; [] : none (each costs a dynamics
                                    #   training: 13-27 min a scene at the default scale, more on GranularPush, README)

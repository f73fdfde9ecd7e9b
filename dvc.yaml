# The intphys pipeline. Every hyperparameter lives in params.yaml; cmd passes paths only.
# DVC does not follow imports: each stage lists the intphys modules it imports.
vars:
  - scene_names: [FluidPour, FluidCubeShake, GranularPush]

stages:
  simulate:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/simulate.py --scene ${item} --params params.yaml
        --out data/sim/${item}.zarr --metrics metrics/simulate/${item}.json
      deps:
        - stages/simulate.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/io
        - intphys/sim
      params:
        - scale
        - seed
        - scales
        - units
        - split
        - scenes.${item}
        - simulate
      outs:
        - data/sim/${item}.zarr
      metrics:
        - metrics/simulate/${item}.json:
            cache: false

  render:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/render.py --scene ${item} --params params.yaml --sim data/sim/${item}.zarr
        --out data/render/${item}.zarr --metrics metrics/render/${item}.json --plots plots/render/${item}
      deps:
        - stages/render.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/io
        - intphys/render
        - data/sim/${item}.zarr
      params:
        - scale
        - render
        - scenes.${item}.table_size_xy
      outs:
        - data/render/${item}.zarr
      metrics:
        - metrics/render/${item}.json:
            cache: false
      plots:
        - plots/render/${item}/mosaic.gif:
            cache: false
        - plots/render/${item}/masks.png:
            cache: false

  train_perception:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/train_perception.py --scene ${item} --params params.yaml --render data/render/${item}.zarr
        --checkpoint models/perception/${item}.pt --metrics metrics/perception/${item}.json
        --plots plots/perception/${item} --live dvclive/perception/${item}
      deps:
        - stages/train_perception.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/runtime.py
        - intphys/io
        - intphys/perception
        - intphys/render
        - data/render/${item}.zarr
      params:
        - scale
        - seed
        - perception
        - render.views
      outs:
        - models/perception/${item}.pt:
            persist: true
      metrics:
        - metrics/perception/${item}.json:
            cache: false
      plots:
        - plots/perception/${item}/reconstruction.png:
            cache: false
        - dvclive/perception/${item}/plots/metrics:  # persisted with the checkpoint: a resumed run appends
            x: step
            cache: false
            persist: true

  extract_points:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/extract_points.py --scene ${item} --params params.yaml --render data/render/${item}.zarr
        --sim data/sim/${item}.zarr --checkpoint models/perception/${item}.pt --out data/points/${item}.zarr
        --metrics metrics/points/${item}.json --plots plots/points/${item}
      deps:
        - stages/extract_points.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/io
        - intphys/perception
        - intphys/points
        - intphys/render
        - data/render/${item}.zarr
        - data/sim/${item}.zarr
        - models/perception/${item}.pt
      params:
        - scale
        - seed
        - perception
        - render.views
        - points
      outs:
        - data/points/${item}.zarr
        - plots/points/${item}/counts.csv:  # drawn by the top-level plots below
            cache: false
      metrics:
        - metrics/points/${item}.json:
            cache: false
      plots:
        - plots/points/${item}/points.png:
            cache: false

  train_dynamics:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/train_dynamics.py --scene ${item} --params params.yaml --points data/points/${item}.zarr
        --sim data/sim/${item}.zarr --render data/render/${item}.zarr --checkpoint models/dynamics/${item}.pt
        --rollouts data/rollouts/${item}.zarr --metrics metrics/dynamics/${item}.json
        --plots plots/dynamics/${item} --live dvclive/dynamics/${item}
      deps:
        - stages/train_dynamics.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/io
        - intphys/dynamics
        - intphys/metrics
        - intphys/perception
        - intphys/points
        - intphys/render
        - data/points/${item}.zarr
        - data/sim/${item}.zarr
        - data/render/${item}.zarr
      params:
        - scale
        - seed
        - points.min_points
        - dynamics
      outs:
        - models/dynamics/${item}.pt:
            persist: true
        - data/rollouts/${item}.zarr
        - plots/dynamics/${item}/chamfer_ind.csv:
            cache: false
        - plots/dynamics/${item}/chamfer_ood.csv:
            cache: false
      metrics:
        - metrics/dynamics/${item}.json:
            cache: false
      plots:
        - plots/dynamics/${item}/rollout.gif:
            cache: false
        - dvclive/dynamics/${item}/plots/metrics:  # persisted with the checkpoint: a resumed run appends
            x: step
            cache: false
            persist: true

  train_dynamics_ablation:  # the paper's ablation: GranularPush's dynamics without the spacing loss
    cmd: >-
      python stages/train_dynamics.py --scene GranularPush --ablation no_spacing --params params.yaml
      --points data/points/GranularPush.zarr --sim data/sim/GranularPush.zarr --render data/render/GranularPush.zarr
      --checkpoint models/ablation/GranularPush_no_spacing.pt --rollouts data/ablation/GranularPush_no_spacing.zarr
      --metrics metrics/ablation/GranularPush_no_spacing.json --plots plots/ablation/GranularPush_no_spacing
      --live dvclive/ablation/GranularPush_no_spacing
    deps:
      - stages/train_dynamics.py
      - intphys/runtime.py
      - intphys/__init__.py
      - intphys/cli.py
      - intphys/config.py
      - intphys/labels.py
      - intphys/io
      - intphys/dynamics
      - intphys/metrics
      - intphys/perception
      - intphys/points
      - intphys/render
      - data/points/GranularPush.zarr
      - data/sim/GranularPush.zarr
      - data/render/GranularPush.zarr
    params:
      - scale
      - seed
      - points.min_points
      - dynamics
    outs:
      - models/ablation/GranularPush_no_spacing.pt:
          persist: true
      - data/ablation/GranularPush_no_spacing.zarr
      - plots/ablation/GranularPush_no_spacing/chamfer_ind.csv:
          cache: false
      - plots/ablation/GranularPush_no_spacing/chamfer_ood.csv:
          cache: false
    metrics:
      - metrics/ablation/GranularPush_no_spacing.json:
          cache: false
    plots:
      - plots/ablation/GranularPush_no_spacing/rollout.gif:
          cache: false
      - dvclive/ablation/GranularPush_no_spacing/plots/metrics:
          x: step
          cache: false
          persist: true

  train_upper_bound:  # the correspondence upper bound (DPI-Net's setting), for the scenes in upper_bound.scenes only
    foreach: ${upper_bound.scenes}
    do:
      cmd: >-
        python stages/train_dynamics.py --scene ${item} --supervision particles --params params.yaml
        --points data/points/${item}.zarr --sim data/sim/${item}.zarr --render data/render/${item}.zarr
        --checkpoint models/upper_bound/${item}.pt --rollouts data/upper_bound/${item}.zarr
        --metrics metrics/upper_bound/${item}.json --plots plots/upper_bound/${item} --live dvclive/upper_bound/${item}
      deps:
        - stages/train_dynamics.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/io
        - intphys/dynamics
        - intphys/metrics
        - intphys/perception
        - intphys/points
        - intphys/render
        - data/points/${item}.zarr
        - data/sim/${item}.zarr
        - data/render/${item}.zarr
      params:
        - scale
        - seed
        - points.min_points
        - dynamics
      outs:
        - models/upper_bound/${item}.pt:
            persist: true
        - data/upper_bound/${item}.zarr
        - plots/upper_bound/${item}/chamfer_ind.csv:
            cache: false
        - plots/upper_bound/${item}/chamfer_ood.csv:
            cache: false
      metrics:
        - metrics/upper_bound/${item}.json:
            cache: false
      plots:
        - plots/upper_bound/${item}/rollout.gif:
            cache: false
        - dvclive/upper_bound/${item}/plots/metrics:
            x: step
            cache: false
            persist: true

  upper_bound_report:  # ours against the upper bound, for the scenes in upper_bound.scenes only
    foreach: ${upper_bound.scenes}
    do:
      cmd: >-
        python stages/upper_bound.py --scene ${item} --params params.yaml --ours metrics/dynamics/${item}.json
        --upper metrics/upper_bound/${item}.json --ours-curves plots/dynamics/${item}
        --upper-curves plots/upper_bound/${item} --report reports/upper_bound/${item}.md
      deps:
        - stages/upper_bound.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/report.py
        - intphys/metrics
        - intphys/io
        - intphys/perception
        - intphys/points
        - intphys/render
        - metrics/dynamics/${item}.json
        - metrics/upper_bound/${item}.json
        - plots/dynamics/${item}/chamfer_ind.csv
        - plots/dynamics/${item}/chamfer_ood.csv
        - plots/upper_bound/${item}/chamfer_ind.csv
        - plots/upper_bound/${item}/chamfer_ood.csv
      params:
        - scale
        - seed
      outs:
        - reports/upper_bound/${item}.md:
            cache: false
        - reports/upper_bound/${item}.png:
            cache: false

  wide_pusher:  # the paper's wider-pusher test on GranularPush
    cmd: >-
      python stages/wide_pusher.py --params params.yaml --render data/render/GranularPush.zarr
      --sim data/sim/GranularPush.zarr --points data/points/GranularPush.zarr
      --perception models/perception/GranularPush.pt --dynamics models/dynamics/GranularPush.pt
      --out data/wide_pusher --metrics metrics/wide_pusher.json --plots plots/wide_pusher
    deps:
      - stages/wide_pusher.py
      - intphys/runtime.py
      - intphys/__init__.py
      - intphys/cli.py
      - intphys/config.py
      - intphys/labels.py
      - intphys/io
      - intphys/dynamics
      - intphys/metrics
      - intphys/perception
      - intphys/points
      - intphys/render
      - intphys/sim
      - data/render/GranularPush.zarr
      - data/sim/GranularPush.zarr
      - data/points/GranularPush.zarr
      - models/perception/GranularPush.pt
      - models/dynamics/GranularPush.pt
    params:
      - scale
      - seed
      - scales
      - units
      - split
      - scenes.GranularPush
      - simulate
      - render
      - perception
      - points
      - dynamics
      - evaluate.wide_pusher
      - evaluate.gif_fps
    outs:
      - data/wide_pusher
      - plots/wide_pusher:
          cache: false
    metrics:
      - metrics/wide_pusher.json:
          cache: false

  train_baselines:
    foreach: ${scene_names}
    do:
      cmd: >-
        python stages/train_baselines.py --scene ${item} --params params.yaml --render data/render/${item}.zarr
        --sim data/sim/${item}.zarr --points data/points/${item}.zarr --checkpoints models/baselines/${item}
        --rollouts data/baselines/${item}.zarr --metrics metrics/baselines/${item}.json
        --plots plots/baselines/${item} --live dvclive/baselines/${item}
      deps:
        - stages/train_baselines.py
        - intphys/runtime.py
        - intphys/__init__.py
        - intphys/cli.py
        - intphys/config.py
        - intphys/labels.py
        - intphys/baselines
        - intphys/io
        - intphys/dynamics
        - intphys/metrics
        - intphys/perception
        - intphys/points
        - intphys/render
        - data/render/${item}.zarr
        - data/sim/${item}.zarr
        - data/points/${item}.zarr
      params:
        - scale
        - seed
        - baselines
        - perception
        - points
      outs:
        - models/baselines/${item}:
            persist: true
        - data/baselines/${item}.zarr
        - plots/baselines/${item}/chamfer_ind.csv:
            cache: false
        - plots/baselines/${item}/chamfer_ood.csv:
            cache: false
      metrics:
        - metrics/baselines/${item}.json:
            cache: false
      plots:
        - plots/baselines/${item}/reconstruction.png:
            cache: false
        - dvclive/baselines/${item}/nerfdy/plots/metrics:
            x: step
            cache: false
            persist: true
        - dvclive/baselines/${item}/ae/plots/metrics:
            x: step
            cache: false
            persist: true

  evaluate:
    cmd: >-
      python stages/evaluate.py --params params.yaml --root . --report reports/results.md
      --metrics metrics/evaluate.json
    deps:
      - stages/evaluate.py
      - intphys/runtime.py
      - intphys/__init__.py
      - intphys/cli.py
      - intphys/config.py
      - intphys/labels.py
      - intphys/report.py
      - intphys/metrics
      - intphys/io
      - intphys/perception
      - intphys/points
      - intphys/render
      - metrics/perception/FluidPour.json
      - metrics/perception/FluidCubeShake.json
      - metrics/perception/GranularPush.json
      - metrics/baselines/FluidPour.json
      - metrics/baselines/FluidCubeShake.json
      - metrics/baselines/GranularPush.json
      - metrics/dynamics/FluidPour.json
      - metrics/dynamics/FluidCubeShake.json
      - metrics/dynamics/GranularPush.json
      - metrics/ablation/GranularPush_no_spacing.json
      - metrics/wide_pusher.json
      - plots/dynamics/FluidPour/chamfer_ind.csv
      - plots/baselines/FluidPour/chamfer_ind.csv
      - plots/dynamics/FluidPour/chamfer_ood.csv
      - plots/baselines/FluidPour/chamfer_ood.csv
      - plots/dynamics/FluidCubeShake/chamfer_ind.csv
      - plots/baselines/FluidCubeShake/chamfer_ind.csv
      - plots/dynamics/FluidCubeShake/chamfer_ood.csv
      - plots/baselines/FluidCubeShake/chamfer_ood.csv
      - plots/dynamics/GranularPush/chamfer_ind.csv
      - plots/baselines/GranularPush/chamfer_ind.csv
      - plots/dynamics/GranularPush/chamfer_ood.csv
      - plots/baselines/GranularPush/chamfer_ood.csv
      - plots/ablation/GranularPush_no_spacing/chamfer_ind.csv
      - plots/ablation/GranularPush_no_spacing/chamfer_ood.csv
      - plots/wide_pusher
      - data/sim/FluidPour.zarr
      - data/render/FluidPour.zarr
      - data/rollouts/FluidPour.zarr
      - data/baselines/FluidPour.zarr
      - data/sim/FluidCubeShake.zarr
      - data/render/FluidCubeShake.zarr
      - data/rollouts/FluidCubeShake.zarr
      - data/baselines/FluidCubeShake.zarr
      - data/sim/GranularPush.zarr
      - data/render/GranularPush.zarr
      - data/rollouts/GranularPush.zarr
      - data/baselines/GranularPush.zarr
    params:
      - scale
      - seed
      - perception.sizes
      - baselines.sizes
      - dynamics.sizes
      - dynamics.rollout_steps
      - dynamics.rotation_augment
      - dynamics.centroid_weight
      - dynamics.frame_average
      - dynamics.base_motion
      - dynamics.rollout_dtype
      - dynamics.domain_clamp
      - dynamics.shape_walls
      - points.cube_labels
      - evaluate
    outs:
      - reports/results.md:
          cache: false
      - reports/figures:
          cache: false
    metrics:
      - metrics/evaluate.json:
          cache: false

plots:
  - extracted points per object, FluidPour:
      x: frame
      y:
        plots/points/FluidPour/counts.csv: [fluid]
  - extracted points per object, FluidCubeShake:
      x: frame
      y:
        plots/points/FluidCubeShake/counts.csv: [fluid, cube0, cube1]
  - extracted points per object, GranularPush:
      x: frame
      y:
        plots/points/GranularPush/counts.csv: [granular]
  - rollout Chamfer to the particles, InD, FluidPour:
      x: step
      y:
        plots/dynamics/FluidPour/chamfer_ind.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/FluidPour/chamfer_ind.csv: [nerfdy_truth]
  - rollout Chamfer to the particles, OoD, FluidPour:
      x: step
      y:
        plots/dynamics/FluidPour/chamfer_ood.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/FluidPour/chamfer_ood.csv: [nerfdy_truth]
  - rollout Chamfer to the particles, InD, FluidCubeShake:
      x: step
      y:
        plots/dynamics/FluidCubeShake/chamfer_ind.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/FluidCubeShake/chamfer_ind.csv: [nerfdy_truth]
  - rollout Chamfer to the particles, OoD, FluidCubeShake:
      x: step
      y:
        plots/dynamics/FluidCubeShake/chamfer_ood.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/FluidCubeShake/chamfer_ood.csv: [nerfdy_truth]
  - rollout Chamfer to the particles, InD, GranularPush:
      x: step
      y:
        plots/dynamics/GranularPush/chamfer_ind.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/GranularPush/chamfer_ind.csv: [nerfdy_truth]
  - rollout Chamfer to the particles, OoD, GranularPush:
      x: step
      y:
        plots/dynamics/GranularPush/chamfer_ood.csv: [model_truth, static_truth, follow_shape_truth]
        plots/baselines/GranularPush/chamfer_ood.csv: [nerfdy_truth]
  - spacing-loss ablation, GranularPush, InD:
      x: step
      y:
        plots/dynamics/GranularPush/chamfer_ind.csv: [model_truth]
        plots/ablation/GranularPush_no_spacing/chamfer_ind.csv: [model_truth]
  - spacing-loss ablation, GranularPush, OoD:
      x: step
      y:
        plots/dynamics/GranularPush/chamfer_ood.csv: [model_truth]
        plots/ablation/GranularPush_no_spacing/chamfer_ood.csv: [model_truth]

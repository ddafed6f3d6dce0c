# yaml-language-server: $schema=schema.json
# The paper's example (Cothren et al., IFAC 2023, Sec. 5): a unicycle behind a
# low-level stabilizer drives through a roundabout to five waypoints, avoiding the
# island and a parked object, with a camera image read by a neural network.
# Every field is documented in `percopt config schema` and docs/config.md.

name: roundabout

seed: 0

scene:
  workspace:
    a: [-1.0, 1.0]
    b: [-1.0, 1.0]
  roundabout:
    center: [0.32, -0.11]
    island_radius: 0.25
    outer_radius: 0.5
    lane_mark: true
  roads:
  - name: west
    points:
    - [-1.05, -0.14]
    - [-0.05, -0.14]
    width: 0.16
  - name: east
    points:
    - [0.7, -0.22]
    - [1.05, -0.26]
    width: 0.16
  - name: north
    points:
    - [0.32, 0.3]
    - [0.32, 1.05]
    width: 0.16
  - name: south
    points:
    - [0.32, -0.52]
    - [0.32, -1.05]
    width: 0.16
  obstacles:
  - velocity: [0.0, 0.0]
    name: island
    kind: disc
    center: [0.32, -0.11]
    radius: 0.25
  - velocity: [0.0, 0.0]
    name: parked
    kind: disc
    center: [-0.33, 0.0]
    radius: 0.05
  - velocity: [0.0, 0.0]
    name: workspace
    kind: enclosure
    vertices:
    - [-1.0, -1.0]
    - [1.0, -1.0]
    - [1.0, 1.0]
    - [-1.0, 1.0]
  start: [-0.87, -0.14, 0.0]
  waypoints:
  - [-0.55, -0.14]
  - [-0.15, -0.16]
  - [0.05, -0.32]
  - [0.3, -0.45]
  - [0.81, -0.26]

camera:
  size: 64
  center: [0.0, 0.0]
  extent: 2.0

render:
  # realistic: red distractors, occlusion, shadows, white balance, motion blur, sensor noise
  # and JPEG (docs/perception-difficulty.md) -- a colour threshold fails, the network does
  # not. configs/paper.yaml has the paper's easy images (difficulty: paper).
  difficulty: realistic
  vehicle_size: 0.1
  vehicle_color: [220, 30, 30]
  texture_seed: 7
  randomize: {brightness: 0.08, contrast: 0.08, noise: 3.0, blur: 0.0, distractors: 2}
  effects: {}

dataset:
  n: 94500
  r_tr: 0.05
  shard_size: 16384
  chunk_size: 2048
  workers: 2
  cells: {nx: 20, ny: 20, min_road_fraction: 0.3}

model:
  preset: default   # fills head, width, depth, stem, stem_stride (`percopt config show` prints them)
  heading: false
  window: 1           # soft-argmax over the 3x3 heatmap cells around the peak (docs/perception.md)

train:
  steps: 10000       # the stopping rule: the same bytes on a busy machine or a quiet one (docs/perception.md)
  epochs: null
  budget: null       # optional wall-clock cap on the whole run, e.g. 30m
  snapshots: []
  batch_size: 64     # 4.8x the steps of 256 in the same budget, a quarter less error (docs/perception.md)
  lr: 0.006          # at batch 64: p99 and the accepted p99.9 lower than with 0.003 (docs/perception.md)
  weight_decay: 0.0001
  split: [0.05, 0.05, 0.06]
  max_test: 5000
  delta: 0.01
  augment: true
  threads: null
  device: cpu
  heatmap_loss: 0.5    # cross-entropy that peaks the heatmap at the true position
  calibration: 20000   # fresh-image training: calibration images (delta 1e-4 needs 9,999)

plant:
  kind: unicycle
  kappa: 4.0
  A: null
  B: null
  E: null
  x0: null
  disturbance:
    kind: none
    amplitude: [0.0, 0.0]
    frequency: 0.0
    phase: 0.0

cost:
  phi: {kind: zero, weight: 0.0, target: null}
  lambda0: 0.002
  gamma: 0.002
  safety: 0.02
  barrier: true

controller:
  eta: 0.05
  Uc: {kind: box, lower: null, upper: null, vertices: null}
  u0: null
  schedule: {kind: time, period: 6.0, radius: 0.05}

simulation:
  tau: 0.05
  horizon: 600
  substeps: 4
  integrator: rk4
  episodes: 1
  start_spread: [0.02, 0.2]
  log_images: true
  log_episodes: 4

perception: {kind: exact, noise: 0.0, noise_kind: bounded, batch_size: 1024, reject_below: auto, device: cpu}

bounds:
  variant: corrected
  constants: {d1: null, d2: null, d3: null, mu: null, l_u: null, l_x: null, l_hu: null, sigma_w: null,
    drift: null, eps: null, z0: null}
  delta: 0.05
  k: 100

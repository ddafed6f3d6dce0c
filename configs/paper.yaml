# yaml-language-server: $schema=schema.json
# The paper's experiment as printed (Cothren et al., IFAC 2023, Sec. 5); `make paper` runs it.
# phi_k = 0, lambda_k = 1/exp(0.1 k) stated in the paper's map units -- image pixels, 64 px
# for the 2 m view (cost.units: 32 px per metre; in metres the same lambda_k throws the first
# input 0.8-1 m, in pixels the first step is the tracking step, docs/paper.md) -- 94,500
# images of 64x64, the cell classifier (model.preset: paper), the network in the loop, the
# waypoints and obstacles of Fig. 2. The paper's easy images (render.difficulty: paper:
# one red square on a green and grey background, light jitter, sensor noise, a few
# non-red distractors). Values the paper does not give are listed in docs/paper.md with
# what we chose. Every field is documented in `percopt config schema`.

name: paper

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
  difficulty: paper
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
  preset: paper
  heading: false

train:
  epochs: null
  budget: 5m
  batch_size: 256
  lr: 0.003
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
  lambda0: 1.0
  gamma: 0.1
  units: 32.0
  safety: 0.01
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

perception: {kind: network, noise: 0.0, noise_kind: bounded, batch_size: 1024, reject_below: 0.0, gate: null, max_held: 3}  # acts on every estimate inside F_k; an estimate outside is a hold, at most 3 in a row, then a step from the prediction h(u_k-1) (docs/theory.md)

bounds:
  variant: corrected
  constants: {d1: null, d2: null, d3: null, mu: null, l_u: null, l_x: null, l_hu: null, sigma_w: null,
    drift: null, eps: null, z0: null}
  delta: 0.05
  k: 100

# yaml-language-server: $schema=schema.json
# The roundabout that Theorem 1 certifies soundly (docs/theory.md, "A certified roundabout").
#
# Same scene, camera, rendering, dataset and network as configs/roundabout.yaml (a model trained
# there is the model here: the images are the same), with these changes -- each is what one of
# the theorem's constants needs, found with `percopt bounds configs/certified.yaml --derive
# --design` and checked with `percopt bounds ... --log`:
#
# * route (scene.start, scene.waypoints, controller.schedule.period 6 -> 4 s): 12 waypoints
#   instead of 5. The free space F_k keeps, for each obstacle, the half-plane tangent at the
#   point nearest the vehicle; a waypoint beyond that line (the default route's, behind the
#   island and past the parked car) puts u*_k on the constraint, where the slack is about
#   lambda / (how far beyond) and the local l_x = 1 + lambda sum 1/s^2 is 10-100. Every target
#   of this route is inside F_k, with slack >= 0.12 m, from every point of the chord that leads
#   to it (west road 3.5 cm south of its centre to pass the parked car; the ring at 0.45 m from
#   its centre, at most 28 degrees per step). Largest jump 0.30 m (the drift).
# * cost.lambda0 0.002 -> 5e-6, cost.safety 0.02 -> 0: l_x = 1 + lambda0 M / delta^2 = 1.017.
#   The asymptotic gain grows like l_x^2 (eta must stay below 2 mu / l^2), and no barrier weight
#   keeps a constrained optimum >= delta away with l_x near 1, so the route keeps the constraints
#   inactive and the barrier is a weak safeguard; the certificate's region check (every slack
#   >= bounds.delta at every sample) is what verifies that the vehicle kept clear. With safety
#   0 the vehicle's body stays >= bounds.delta = 3 cm from every obstacle at every sample.
# * simulation.tau 0.05 -> 1 s (kappa tau = 4: the worst heading contracts by c_w = 0.038 per
#   sample; the corrected M1 needs c_w < g / (1 + g), g = mu / (2 l_x), i.e. tau > 0.46 s),
#   horizon 52 samples (the 12 waypoints x 4 s + 4 s), substeps 20 (RK4 step 0.05 s as before).
# * controller.eta 0.05 -> 0.95 (close to mu / l^2: one step nearly reaches the optimum).
# * perception: the network (pass --model MODEL_DIR), never held (reject_below 0, gate null): the theorem
#   assumes a gradient step at every sample.
# * bounds: eps is the model's split-conformal eps_hat at delta = 1e-4 per sample, so the bound
#   holds for all 53 samples of an episode with probability >= 1 - 53e-4; bounds.delta = 0.03 m.
#
# The route is designed for perception errors up to about 4 cm (1.3 px): beyond that the
# estimate or the commanded position comes closer than delta to an obstacle somewhere and
# `percopt bounds --log` says where (exit 1).
name: certified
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
  start: [-0.8, -0.235, 0.0]
  waypoints:
  - [-0.5, -0.235]
  - [-0.382, -0.235]
  - [-0.291, -0.235]
  - [-0.128, -0.235]
  - [-0.042, -0.377]
  - [0.076, -0.488]
  - [0.226, -0.55]
  - [0.388, -0.555]
  - [0.541, -0.502]
  - [0.666, -0.398]
  - [0.745, -0.256]
  - [0.78, -0.24]
camera:
  size: 64
  center: [0.0, 0.0]
  extent: 2.0
render:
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
  preset: default   # as configs/roundabout.yaml: a model trained there serves this route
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
  lambda0: 5.0e-06
  gamma: 0.002
  safety: 0.0
  barrier: true
controller:
  eta: 0.95
  Uc: {kind: box, lower: null, upper: null, vertices: null}
  u0: null
  schedule: {kind: time, period: 4.0, radius: 0.05}
simulation:
  tau: 1.0
  horizon: 52
  substeps: 20
  integrator: rk4
  episodes: 1
  start_spread: [0.02, 0.2]
  log_images: true
  log_episodes: 4
perception: {kind: network, noise: 0.0, noise_kind: bounded, batch_size: 1024, reject_below: 0.0, gate: null}
bounds:
  variant: all
  constants: {d1: null, d2: null, d3: null, mu: null, l_u: null, l_x: null, l_hu: null, sigma_w: null, drift: null,
    eps: null, z0: null}
  eps: {kind: conformal, delta: 0.0001}
  delta: 0.03
  k: 52

# yaml-language-server: $schema=schema.json
# The roundabout that Theorem 1 certifies soundly (docs/theory.md, "A certified roundabout").
#
# Same scene, camera, rendering, dataset and network as configs/roundabout.yaml (a model trained
# there is the model here: the images are the same), with these changes -- each is what one of
# the theorem's constants needs, found with `percopt bounds configs/certified.yaml --derive
# --design` and checked with `percopt bounds ... --log`:
#
# * route (scene.start, scene.waypoints, controller.schedule.period 6 -> 2 s): 34 waypoints, the
#   12 of the previous route with two more between each pair (every target inside F_k with slack
#   >= 0.12 m from the chord that leads to it: the west road 3.5 cm south of its centre past the
#   parked car, the ring at 0.45 m from its centre); the largest jump 0.056 m. The a priori tube
#   (docs/theory.md, "The a priori tube") is as wide as the drift after a switch; short jumps keep
#   it inside the region. The start is 5 cm before the first waypoint.
# * cost.lambda0 0.002 -> 5e-6, cost.safety 0.02 -> 0: l_x = 1 + lambda0 M / delta^2 = 1.017.
#   The asymptotic gain grows like l_x^2, so the route keeps the constraints inactive and the
#   barrier is a weak safeguard; the tube check proves the vehicle keeps clear (its corners too).
# * simulation.tau 0.05 -> 1 s (kappa tau = 4: c_w = 0.038), horizon 70 (34 waypoints x 2 s + 2 s),
#   substeps 20 (RK4 step 0.05 s as before); controller.eta 0.05 -> 0.95.
# * perception: the network (--model MODEL_DIR) with the confidence gate on (reject_below auto,
#   the motion gate 4 cm) and perception.max_held 0: a rejected estimate is replaced at once by the
#   prediction h(u_k-1) (no hold). Measured with `percopt bounds --derive`: with H = 0 the tube
#   certifies eps up to 2.19 cm, as without the gate; with H = 1, 2, 3 it certifies nothing even
#   with exact estimates (a hold at a waypoint switch leaves u behind by a whole jump).
# * bounds: eps over accepted estimates; bounds.delta = 0.03 m.
#
# `percopt bounds configs/certified.yaml --derive --set perception.kind=noisy --set
# perception.noise=0.02` certifies a priori (the tube with 2 cm errors). With a network, eps must
# be about 2 cm or less over the accepted estimates for the tube to stay in the region: today's
# networks do not get there (docs/theory.md, "A certified roundabout": the numbers).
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
  start: [-0.55, -0.235, 0.0]
  waypoints:
  - [-0.5000, -0.2350]
  - [-0.4607, -0.2350]
  - [-0.4213, -0.2350]
  - [-0.3820, -0.2350]
  - [-0.3517, -0.2350]
  - [-0.3213, -0.2350]
  - [-0.2910, -0.2350]
  - [-0.2367, -0.2350]
  - [-0.1823, -0.2350]
  - [-0.1280, -0.2350]
  - [-0.0993, -0.2823]
  - [-0.0707, -0.3297]
  - [-0.0420, -0.3770]
  - [-0.0027, -0.4140]
  - [0.0367, -0.4510]
  - [0.0760, -0.4880]
  - [0.1260, -0.5087]
  - [0.1760, -0.5293]
  - [0.2260, -0.5500]
  - [0.2800, -0.5517]
  - [0.3340, -0.5533]
  - [0.3880, -0.5550]
  - [0.4390, -0.5373]
  - [0.4900, -0.5197]
  - [0.5410, -0.5020]
  - [0.5827, -0.4673]
  - [0.6243, -0.4327]
  - [0.6660, -0.3980]
  - [0.6923, -0.3507]
  - [0.7187, -0.3033]
  - [0.7450, -0.2560]
  - [0.7567, -0.2507]
  - [0.7683, -0.2453]
  - [0.7800, -0.2400]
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
  schedule: {kind: time, period: 2.0, radius: 0.05}
simulation:
  tau: 1.0
  horizon: 70
  substeps: 20
  integrator: rk4
  episodes: 1
  start_spread: [0.02, 0.2]
  log_images: true
  log_episodes: 4
perception: {kind: network, noise: 0.0, noise_kind: bounded, batch_size: 1024, reject_below: auto, gate: 0.04, max_held: 0}
bounds:
  variant: all
  constants: {d1: null, d2: null, d3: null, mu: null, l_u: null, l_x: null, l_hu: null, sigma_w: null, drift: null,
    eps: null, z0: null}
  eps: {kind: conformal, delta: 0.0001}
  delta: 0.03
  k: 70

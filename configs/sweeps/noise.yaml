# yaml-language-server: $schema=../sweep-schema.json
# How the tracking error grows with the perception error (Theorem 1: linearly in eps),
# Monte Carlo over 5 seeds: bounded noise of radius `perception.noise` metres.
#
#   percopt sweep configs/sweeps/noise.yaml --out noise
name: noise
base: ../roundabout.yaml
set:
  perception.kind: noisy
  perception.noise_kind: bounded
  simulation.tau: 1.0
  controller.eta: 0.02
axes:
  perception.noise: {logspace: [0.001, 0.1, 6]}
  seed: {range: 5}
compute:
  simulate: {episodes: 4}
  bounds: {derive: true}

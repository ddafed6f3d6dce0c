# yaml-language-server: $schema=../sweep-schema.json
# Where does the closed loop track, and where does Theorem 1 certify it?
# The default roundabout scene with exact perception, over the sampling period tau and
# the step size eta. results.csv holds the empirical tracking error of every point and
# the theorem's verdict, rho(M1) and asymptotic radius (printed and corrected);
# stability_map.png draws the error with the Schur boundary rho(M1) = 1 over it.
#
#   percopt sweep configs/sweeps/tau_eta.yaml --out tau-eta
#
# 64 points x 4 episodes x 600 samples: about 2 minutes on 2 cores.
name: tau_eta
base: ../roundabout.yaml
axes:
  simulation.tau: {linspace: [0.1, 2.0, 8]}
  controller.eta: {logspace: [0.001, 1.0, 8]}
mode: grid
compute:
  simulate: {episodes: 4}
  bounds: {derive: true}

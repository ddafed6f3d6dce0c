"""Perception: the map p_hat from camera images to positions, its training and its error.

Owns: :mod:`.model` (the network and its heads), :mod:`.train` (training, calibration),
:mod:`.estimators` (the ``Estimator`` protocol: exact, noisy, network, centroid),
:mod:`.metrics` (error statistics, the conformal ``eps_hat``), :mod:`.centroid` (the
colour-threshold baseline), :mod:`.compare` and :mod:`.footprint` (the network's working
memory per image, for the resource checks), :mod:`.backends` (ways to run the forward pass:
torch and ONNX Runtime, no compiled code of ours). Only this package imports torch, and only lazily, so the simulator and the bounds run without
loading it.

Paper: the perception map ``p_hat`` and its error bound ``eps`` (``x_hat_k = p_hat(zeta_k)``),
the ResNet over road-pixel classes of Sec. 5.

May import: core, world, imaging.
"""

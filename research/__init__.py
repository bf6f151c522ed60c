"""The research pipeline behind the uncertainty model (never shipped in the extension zip):

* ``generate`` / ``procedural`` (Blender side) and ``data``: the training data, 3DGS trained on
  random view subsets of random procedural objects, with the renders' true errors;
* ``training``: the two networks trained on that data (the weights in core/weights/);
* ``calibration``: the quality estimate's linear calibration, fitted on benchmark scans.

Commands: ``python -m auto3r.research uq-data | uq-train | calibrate`` (``--help`` each). The
product only loads what these write (core/uncertainty/network.py, estimate.py); it never
imports this package.
"""

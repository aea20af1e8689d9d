"""gtsam-sensor-models: probabilistic sensor models (Thrun, Burgard, Fox ch. 6) as GTSAM factors.

Import submodules directly (``from factors import beam, landmark``); nothing heavy (open3d)
is imported here.
"""
__version__ = "0.1.0"

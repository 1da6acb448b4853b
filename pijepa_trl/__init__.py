"""pijepa_trl: policy-guided MPPI over a JEPA world model, as TorchRL components.

Submodules are imported on demand (``import pijepa_trl.geometry``) so that
``import pijepa_trl`` stays cheap.
"""

__version__ = "0.1.0"

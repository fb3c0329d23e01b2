"""The paper's baselines, through the same interfaces as the GNN.

Dynamics models for the MPC (each a :class:`~soijax.dynamics.interface.PlanningModel`,
fitted by :func:`fit`): :mod:`.msm` (mass-spring), :mod:`.fem` (discrete elastic rod
finite elements), :mod:`.gdoom` (graph dynamics on a handful of keypoints); and a
model-free controller, :mod:`.vs` (visual servoing with an online deformation
Jacobian). :mod:`.ring` orders a loop's unordered particles into a ring, which the
physics models and the keypoints start from.
"""

from soijax.baselines.fitting import FitConfig, FitResult, fit, window_loss
from soijax.baselines.ring import handle_nodes, plane_frame, ring_angles, ring_nodes, ring_order, ring_particles

__all__ = [
    "FitConfig",
    "FitResult",
    "fit",
    "handle_nodes",
    "plane_frame",
    "ring_angles",
    "ring_nodes",
    "ring_order",
    "ring_particles",
    "window_loss",
]

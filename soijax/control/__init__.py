"""Controllers that close the loop: model-free visual servoing (:mod:`.vs`)."""

from soijax.control.vs import VisualServo

__all__ = ["VisualServo"]

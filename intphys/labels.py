"""Pixel and point labels of the data contract (render masks, extracted points)."""

BACKGROUND = 0
"""Background and the table."""
FLUID = 1
GRANULAR = 2
SHAPE = 3
"""Actuated or static shapes: cups, containers, the pusher."""
CUBE0 = 10
"""Rigid body k has label CUBE0 + k."""


def cube_label(k: int) -> int:
    return CUBE0 + k


def label_name(label: int) -> str:
    names = {BACKGROUND: "background", FLUID: "fluid", GRANULAR: "granular", SHAPE: "shapes"}
    return names.get(label, f"cube{label - CUBE0}" if label >= CUBE0 else f"label{label}")

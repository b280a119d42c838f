"""Rope model: which traces form a rope, their order and rest lengths, and Catmull-Rom curves (ch. 3.4)."""
from nrusd.rope.structure import RopeStructure

__all__ = ["RopeStructure"]

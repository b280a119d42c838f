"""Trees: MST skeletons (ch. 2.4), particle-flow crowns (ch. 4), L-systems (ch. 5), branch and leaf geometry."""
from nrusd.tree.model import TreeStructure

__all__ = ["TreeStructure"]

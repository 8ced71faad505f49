"""Sample bags, their ground truth, and the tools that make input bags (``drisf-bags``, see tools.py)."""

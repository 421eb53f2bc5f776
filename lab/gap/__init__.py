"""Sim-to-real gap diagnosis (`scarab gap`, issue 7): replay a log through a fast plant, find
where it disagrees, which DESIGN 5.3 effect explains it and how far the gap shrinks on held-out
data. `plant.py` is the interface every plant implements."""

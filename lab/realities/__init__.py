"""Generated test realities: worlds the diagnosis and the estimators were not built on.

`families` draws them; `withheld` runs the gap tool's withheld-effect suite in each. Nothing
in `lab.gap` or `estimator` imports this package (tests/test_rooms.py): a tool checked here
cannot have been fitted to it.
"""

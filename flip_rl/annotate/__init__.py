"""annotate: query-point grids and trackers that turn demos and videos into flow-annotated clips.

grid.py (the query grid), tracks.py (the shared Tracker interface and its input checks), tracker.py
(``make_tracker``), sim_tracker.py (exact tracks from replayed MuJoCo states), opencv_tracker.py (DIS optical
flow, forward-backward visibility), cotracker.py (adapter for a local CoTracker), pipeline.py (``flip-rl annotate``).
"""

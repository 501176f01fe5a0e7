"""Scenes made by driving the simulator: the procedural generator (``generator``: a candidate
is kept only if the route follower completes it, and a safety-critical one only if a driver
ignoring agents crashes), the benchmark suite built from it (``build``: presets, splits,
manifest) and the CommonRoad import (``commonroad_import``: its expert log is the route
follower's drive)."""

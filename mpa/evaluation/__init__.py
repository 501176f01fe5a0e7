"""Closed-loop evaluation: every (agent, scene, seed) episode, resumable, and its tables."""

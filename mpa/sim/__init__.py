"""Closed-loop simulation: dynamics, tracker, agents, engine, environment."""

"""Counterfactual behaviours of a base plan and their simulator-scored values."""

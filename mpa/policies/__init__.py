"""Open-loop base driving policies (trained by imitation) behind one interface."""

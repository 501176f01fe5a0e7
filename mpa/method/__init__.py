"""The MPA method: diffusion residual adapter, multi-principle Q model, argmax-Q selection,
and the baselines trained on the same counterfactual data."""

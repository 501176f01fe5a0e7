"""MPA: model-based policy adaptation for closed-loop end-to-end driving."""

__version__ = "0.1.0"

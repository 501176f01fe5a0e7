"""Helpers the command modules share: one-line errors and the checked parsing of list options."""

from __future__ import annotations

import math

import typer

from mpa.errors import MPAError

A_STAR_WEIGHTS_HELP = "principle weights route,dist,collision,speed that choose each state's a* (select with the same)"


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


def _weights(text: str, option: str = "--weights") -> tuple[float, float, float, float]:
    """ROUTE,DIST,COLLISION,SPEED: 4 comma-separated finite non-negative numbers."""
    from mpa.sim.rewards import check_weights

    try:
        numbers = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise MPAError(f"{option} must be 4 comma-separated numbers route,dist,collision,speed, got {text!r}") from None
    return check_weights(numbers, option)


def _positive(value: float, option: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise MPAError(f"{option} must be a positive finite number, got {value!r}")
    return value


def _epoch_list(text: str, option: str) -> tuple[int, ...]:
    """Comma-separated positive epochs ('' for none), or an MPAError naming the option."""
    try:
        epochs = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise MPAError(f"{option}: comma-separated epochs such as 20,40, not {text!r}") from None
    if any(e < 1 for e in epochs):
        raise MPAError(f"{option}: epochs must be >= 1, not {text!r}")
    return epochs

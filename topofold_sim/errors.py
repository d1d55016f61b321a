"""Errors of topofold_sim."""

from topofold.errors import TopofoldError


class SimError(TopofoldError):
    """The simulated bench cannot do what was asked (bad parameters, unstable physics, ...)."""

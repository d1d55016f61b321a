"""Errors of the launch tool."""

from topofold.errors import TopofoldError


class LaunchError(TopofoldError):
    """A profile, an override or a launch option is wrong; the message names file and key."""

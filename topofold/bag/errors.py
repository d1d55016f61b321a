"""Errors of topofold.bag: every failure to read or write a bag is one BagError."""

from topofold.errors import TopofoldError


class BagError(TopofoldError):
    """A bag cannot be read or written; the message names the file and what is wrong."""

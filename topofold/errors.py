"""Base error of the topofold tools package; each concern derives its own."""


class TopofoldError(Exception):
    """Something the user can fix; the message names what was wrong and what to do."""

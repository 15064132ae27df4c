"""The exception raised for a user's mistake (a bad file, option or parameter)."""

__all__ = ["UserError"]


class UserError(ValueError):
    """Bad input from a user. The message is one line naming the file, line, key or option.

    The command line prints it without a traceback and exits with status 2.
    """

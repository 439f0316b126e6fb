"""The error a dataset file raises: missing, unreadable or malformed, with a message that names the file."""


class DatasetError(Exception):
    """A dataset file is missing, unreadable or malformed; the message names it."""


class UserError(ValueError):
    """Input the user can fix (a flag, a file, a folder), not a bug: the message is one line naming it, and an entry
    point prints it and exits 2. A ValueError, so that code catching bad values catches it too."""

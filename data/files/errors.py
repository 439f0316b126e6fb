"""The error a dataset file raises: missing, unreadable or malformed, with a message that names the file."""


class DatasetError(Exception):
    """A dataset file is missing, unreadable or malformed; the message names it."""

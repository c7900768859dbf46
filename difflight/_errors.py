"""The one error type for bad user input (files, fields, values)."""


class InputError(ValueError):
    """Bad input from a user: a file, a scene field or a value out of range.

    The message is one line that names the file and/or field and says what is wrong, so the
    command line can print it as is (exit status 2) without a traceback.
    """

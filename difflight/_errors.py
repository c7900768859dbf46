"""The one error type for bad user input (files, fields, values), and the one note type."""


class InputError(ValueError):
    """Bad input from a user: a file, a scene field or a value out of range.

    The message is one line that names the file and/or field and says what is wrong, so the
    command line can print it as is (exit status 2) without a traceback.
    """


class InputNote(UserWarning):
    """Something in good input a user should know of: values taken as the file gives them
    that may not mean what its writer meant (a warning, one line; the command line prints it
    as `difflight: note: ...`)."""

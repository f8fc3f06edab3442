"""The one exception type for mistakes a user can make (bad file, bad config, bad flag).

Its message names the file or field and says what to do; the CLI prints it on one line
and exits with status 2.
"""


class FsjaxError(ValueError):
    """A user-caused error: bad input file, bad configuration value, bad command-line flag."""

"""User-facing input errors: one line, no traceback, exit code 2 (see tools/cli.py)."""


class ScenarioError(Exception):
    """Bad user input (scenario file, CLI value, missing file). The message is one line, shown as is."""

"""Moved to `vlcdata.core.errors`; this name stays until the modules outside vlcdata that import it switch."""

from vlcdata.core.errors import DataError, UserError, cli_errors

__all__ = ["DataError", "UserError", "cli_errors"]

"""User-facing errors: each names the field or file at fault; the CLI prints it and exits 2."""
from __future__ import annotations


class UserError(Exception):
    """Bad input from a user: ``where`` names the field or file, ``message`` says what is wrong."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(f"{where}: {message}")
        self.where = where
        self.message = message

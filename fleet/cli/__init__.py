"""The ``fleet`` command line: one module per subcommand; nothing below imports it."""

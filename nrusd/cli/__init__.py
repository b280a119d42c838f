"""Thin command-line tools over the library: parse, call a core, report (one module per subcommand)."""

"""tui: see README.md."""

"""drivers: see README.md."""

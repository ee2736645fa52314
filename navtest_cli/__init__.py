"""The `navtest` command: one entry point, a subcommand per process."""

"""Command-line interface (`drivepose ...`): a click group whose subcommands import lazily."""

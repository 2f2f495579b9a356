"""Command-line tools (``regformer`` subcommands)."""

"""The command line: one typer app, its options, checks and output."""

"""tomgs_cli: the typer command-line app (argument parsing only; work happens in stage runners)."""

"""The `falldata` command line: thin Typer verbs (main) and the demo pipeline (demo)."""

"""One module per CLI command: NAME-less modules exposing HELP, EXAMPLE, add_arguments(p) and run(args)."""

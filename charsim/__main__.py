"""``python -m charsim`` runs the CLI."""

from charsim.cli.app import main

if __name__ == "__main__":
    main()

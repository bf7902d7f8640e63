"""``python -m plenoptrack`` runs the command-line interface."""

from plenoptrack.cli import main

if __name__ == "__main__":
    main()

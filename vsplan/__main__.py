"""``python -m vsplan`` runs the command line."""

from vsplan.cli import main

if __name__ == "__main__":  # importing the module (e.g. the API reference's autodoc) runs nothing
    main()

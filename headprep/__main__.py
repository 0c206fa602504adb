"""``python -m headprep``: the console script as a module."""

from headprep.cli import main

if __name__ == "__main__":
    main()
